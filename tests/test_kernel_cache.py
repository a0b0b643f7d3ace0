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
