import atexit
import os
import shutil
import sys
import tempfile

# The suite is dominated by XLA compilation (e.g. tests/test_gradients.py: 90 % of its time), and the
# per-module cache clearing below throws compiled programs away: JAX's persistent compilation cache keeps
# them on disk for the rest of the run, shared by the xdist workers and the notebook kernels (they inherit
# the environment); programs that took >= 1 s to compile.  A fresh directory per run, removed at the end, so
# nothing stale survives.  (Its share of the suite's 53 -> 40 min on 2026-12-16 is not separated from the
# trimmed tests; a second run of two test files against a warm cache was 18 % faster.)
if "JAX_COMPILATION_CACHE_DIR" not in os.environ:
    _cache = tempfile.mkdtemp(prefix="jaxsph-test-jax-cache-")
    os.environ["JAX_COMPILATION_CACHE_DIR"] = _cache
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "1")
    atexit.register(shutil.rmtree, _cache, ignore_errors=True)

# The suite compiles hundreds of XLA programs, most of which run for less time than they take to compile, so
# it asks LLVM for no optimisation of the generated CPU code (XLA's own graph passes, fusion included, still
# run): measured alone on this machine, a compile-bound test (the sub-step variants in test_timebins) took
# 25 s against 35 s, and the run-bound Sedov blast 61 s against 81 s.  The numerics are those of the same
# XLA graph; the tests' tolerances are physical, and nothing compares against numbers compiled differently.
# Benchmarks and users' runs keep the default.  To test the default code generation, export
# XLA_FLAGS=--xla_backend_optimization_level=2 (any setting given there is left alone).
if "xla_backend_optimization_level" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " --xla_backend_optimization_level=0").strip()

# relaxed glasses (jaxsph.glass) are cached on disk: the suite makes its own, in a fresh directory per run
# shared by the xdist workers, so that no glass of an earlier run (or of an older jaxsph) is taken as given
if "JAXSPH_GLASS_CACHE" not in os.environ:
    _glasses = tempfile.mkdtemp(prefix="jaxsph-test-glass-")
    os.environ["JAXSPH_GLASS_CACHE"] = _glasses
    atexit.register(shutil.rmtree, _glasses, ignore_errors=True)

# the exact Riemann solver and other references live beside the tests
sys.path.insert(0, os.path.dirname(__file__))

import gc

import pytest


@pytest.fixture(autouse=True, scope="module")
def _release_compiled_programs():
    """Drop JAX's compiled executables after each test module: the suite compiles hundreds of programs in one
    process, and keeping them all alive grows the process by gigabytes."""
    yield
    import jax

    from jaxsph import runner

    runner._advance_fn.cache_clear()
    jax.clear_caches()
    gc.collect()


#: test files by cost (measured, 2 workers on 2 cores): the longest first, so that with ``--dist loadfile``
#: the two workers finish together instead of one starting a long file when the other is almost done
_LONGEST_FIRST = ["tests/test_domains.py", "tests/test_domains_gravity.py", "tests/test_neighbours.py",
                  "tests/test_timebins.py", "tests/test_calibrate.py",
                  "tests/validation/test_viscous_shocks.py", "tests/validation/test_sod.py",
                  "notebooks/viscous_flows.ipynb", "notebooks/agn_bubbles.ipynb",
                  "tests/validation/test_viscous_flows.py", "notebooks/calibrate_viscosity.ipynb",
                  "tests/test_cluster.py", "tests/test_restart.py", "tests/test_gradients.py",
                  "tests/test_sweep.py", "tests/test_cooling.py", "tests/test_gravity.py", "tests/test_output.py",
                  "tests/test_cli.py"]

#: the slow tier: validation runs against analytic solutions, differentiable runs and fits, the cluster,
#: restarts and sweeps (whole runs through the command line), and the notebooks.  ``-m "not slow"`` leaves
#: them out (the fast tier for iterating).  Elsewhere ``@pytest.mark.slow`` marks the whole runs (a run loop
#: or a CLI run), gradients through runs, and the 1-D and 2-D cases of tests parametrised by dimension (the
#: fast tier keeps the 3-D case; the full suite runs all three).
_SLOW = ("tests/validation/", "tests/test_calibrate.py", "tests/test_cluster.py", "tests/test_gradients.py",
         "tests/test_restart.py", "tests/test_sweep.py", "notebooks/")


def _path(config, item) -> str:
    return os.path.relpath(str(item.path), str(config.rootpath)).replace(os.sep, "/")


def pytest_collection_modifyitems(config, items):
    rank = {name: k for k, name in enumerate(_LONGEST_FIRST)}
    for item in items:
        if _path(config, item).startswith(_SLOW):
            item.add_marker(pytest.mark.slow)
    items.sort(key=lambda item: rank.get(_path(config, item), len(rank)))   # stable: files stay together
