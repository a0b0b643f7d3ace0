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
# machine run on two workers, a module per worker (module fixtures start one simulator or PX4
# each); then the real firmware and the timing-sensitive flights, alone, one at a time.
test: $(STAMP)
	@status=0; \
	$(BIN)/python -m pytest -q -n 2 --dist loadfile -m 'not px4 and not serial' || status=$$?; \
	$(BIN)/python -m pytest -q -m 'px4 or serial' || status=$$?; \
	exit $$status

bench: $(STAMP)
	$(BIN)/python benchmarks/nmpc.py --json

clean:
	rm -rf $(VENV) out build *.egg-info
