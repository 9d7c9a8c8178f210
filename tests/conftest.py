"""Shared test setup: JAX's persistent compilation cache and a GPU marker.

MJX compiles take 20-100 s on a CPU, so the compiled functions are module-scoped
fixtures and the cache (``.cache/jax`` in the repository, or $DUSKILL_MJX_CACHE)
carries them across runs.
"""

import os

import pytest

_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR",
                      os.environ.get("DUSKILL_MJX_CACHE", os.path.join(_ROOT, ".cache", "jax")))
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "1")


def pytest_collection_modifyitems(config, items):
    import jax

    if jax.default_backend() == "gpu":
        return
    skip = pytest.mark.skip(reason="needs a GPU")
    for item in items:
        if "gpu" in item.keywords:
            item.add_marker(skip)
