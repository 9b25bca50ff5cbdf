import os
import tempfile

# Deterministic single-threaded BLAS (see ../shared/notes: a first solve took 10x longer without).
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
# The suite's time is mostly XLA compiling small programs once: without the backend's optimisation
# passes test_anatomy + test_solve took 187 s against 235 s (0.5.14, 2 cores, empty caches). The
# programs compute the same operations (the numerics tests hold); users' runs keep the default
# level. Subprocesses (the CLI tests) inherit it; an XLA_FLAGS that sets the level wins.
if "xla_backend_optimization_level" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " --xla_backend_optimization_level=0").strip()
# The program store (on by default) keys programs by a hash of skeljax's sources: after every edit
# each program would be compiled afresh (it never saves what JAX's cache served). The suite uses
# JAX's cache alone; tests/test_programs.py switches the store on where it tests it.
os.environ.setdefault("SKELJAX_PROGRAM_CACHE", "off")
# The program store's per-user key: the tests never create the real ~/.config/skeljax/program-key.
os.environ.setdefault("SKELJAX_KEY_FILE", os.path.join(tempfile.mkdtemp(prefix="skeljax-key-"), "program-key"))

from pathlib import Path

import jax
import pytest

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_rank_promotion", "raise")

SHARED_DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"


@pytest.fixture
def shared_data() -> Path:
    if not SHARED_DATA.is_dir():
        pytest.skip(f"shared data not found at {SHARED_DATA}")
    return SHARED_DATA
