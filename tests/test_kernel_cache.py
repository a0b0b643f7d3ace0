"""numba's cache is keyed by the sources: a change anywhere (a callee's file included) gives a new
directory, so no kernel compiled from older code is loaded (companion.base.kernel_cache)."""
import os
import subprocess
import sys

from companion.base.kernel_cache import source_hash


def test_the_hash_follows_every_source_file(tmp_path):
    pkg = tmp_path / "companion"
    (pkg / "core").mkdir(parents=True)
    (pkg / "core" / "model.py").write_text("def f():\n    return 1\n")
    (pkg / "core" / "nmpc.py").write_text("from companion.core.model import f\n")
    h0 = source_hash([pkg])
    assert h0 == source_hash([pkg])
    (pkg / "core" / "model.py").write_text("def f():\n    return 2\n")  # only the callee changes
    assert source_hash([pkg]) != h0


def test_the_process_uses_the_keyed_directory_or_the_users(tmp_path):
    code = "import companion, numba.core.config as c, os; print(c.CACHE_DIR); print(os.environ['NUMBA_CACHE_DIR'])"
    env = {k: v for k, v in os.environ.items() if k != "NUMBA_CACHE_DIR"}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=120)
    assert out.returncode == 0, out.stderr
    numba_dir, env_dir = out.stdout.split()
    assert numba_dir == env_dir and "ftc-companion" in numba_dir and "numba-" in numba_dir, out.stdout
    own = str(tmp_path / "numba")  # a user's own choice wins
    env["NUMBA_CACHE_DIR"] = own
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=120)
    assert out.stdout.split()[0] == own, out.stdout


def test_prune_removes_other_versions_caches_only(tmp_path, monkeypatch):
    from companion.base import kernel_cache as kc

    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    monkeypatch.delenv("NUMBA_CACHE_DIR", raising=False)
    root = tmp_path / "ftc-companion"
    mine = root / f"numba-{kc.current_hash()}"
    old = root / "numba-0123456789abcdef"
    for d in (mine / "aot-x", old / "aot-y"):
        d.mkdir(parents=True)
        (d / "k.so").write_bytes(b"\0" * 2_000_000)
    (root / "notes").mkdir()  # not a cache directory of ours: left alone
    (root / "numba-short").mkdir()
    res = kc.prune_other_versions()
    assert res["removed"] == [old.name] and res["freed_mb"] == 2.0 and not res["errors"], res
    assert mine.is_dir() and (mine / "aot-x" / "k.so").exists()
    assert (root / "notes").is_dir() and (root / "numba-short").is_dir() and not old.exists()
    assert kc.prune_other_versions()["removed"] == []  # nothing left to remove


def test_prune_leaves_a_users_own_cache_alone(tmp_path, monkeypatch):
    from companion.base import kernel_cache as kc

    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    old = tmp_path / "ftc-companion" / "numba-0123456789abcdef"
    old.mkdir(parents=True)
    monkeypatch.setenv("NUMBA_CACHE_DIR", str(tmp_path / "mine"))
    res = kc.prune_other_versions()
    assert "NUMBA_CACHE_DIR" in res["skipped"] and old.is_dir(), res


def test_warmup_prune_on_the_command_line(tmp_path, monkeypatch, capsys):
    """The flag's wiring: the compile itself is stood in for (with an empty cache it takes half a
    minute of CPU; test_warmup.py and test_aot.py run it), the pruning is real."""
    import json

    import companion.app.warmup as warmup
    from companion.cli import build_parser

    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    monkeypatch.delenv("NUMBA_CACHE_DIR", raising=False)
    old = tmp_path / "ftc-companion" / "numba-fedcba9876543210"
    old.mkdir(parents=True)
    monkeypatch.setattr(warmup, "warm_all", lambda controllers=None: {"kernels": "stood in"})
    args = build_parser(flight_only=True).parse_args(["warmup", "--no-aot", "--prune"])
    assert args.func(args) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["pruned"]["removed"] == [old.name] and not old.exists(), res
