import os
import sys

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

    from jaxsph import simulate

    simulate._advance_fn.cache_clear()
    jax.clear_caches()
    gc.collect()
