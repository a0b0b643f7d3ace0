# Two entry points that work on a fresh clone with only Python 3.11 and pip.
PYTHON ?= python3
VENV   ?= .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed

.PHONY: demo test bench clean venv

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[test,bench]'
	touch $(STAMP)

venv: $(STAMP)

demo: $(STAMP)
	$(BIN)/companion demo --out out/demo

# The suite mostly waits (simulators, PX4 boots, real-time flights): the tests that can share the
# machine run on three workers, a module per worker (module fixtures start one simulator or PX4
# each; measured on this 2-core machine, otherwise idle: 4.4 min, load 1.7, against 5.9 min on
# two); then the real firmware and the timing-sensitive flights, alone, one at a time (4.8 min
# with the two PX4 v1.13 flights).
test: $(STAMP)
	@status=0; \
	$(BIN)/python -m pytest -q -n 3 --dist loadfile -m 'not px4 and not serial' || status=$$?; \
	$(BIN)/python -m pytest -q -m 'px4 or serial' || status=$$?; \
	exit $$status

bench: $(STAMP)
	$(BIN)/python benchmarks/nmpc.py --json

clean:
	rm -rf $(VENV) out build *.egg-info
