"""Test configuration: strict JAX and a persistent compilation cache.

MJX graphs take seconds to compile on a 2-core CPU; the cache (outside the repository, so a
fresh clone on the same machine reuses it) keeps reruns of the suite fast.
"""

import os
from pathlib import Path

import jax
import pytest

_CACHE = Path(os.environ.get("PIWAN_JAX_CACHE", Path.home() / ".cache" / "piwan_jax" / "xla"))
_CACHE.mkdir(parents=True, exist_ok=True)
jax.config.update("jax_compilation_cache_dir", str(_CACHE))
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)


@pytest.fixture(autouse=True)
def strict_rank_promotion(request):
    """Our code never relies on implicit rank promotion; MJX's internals do, so tests that
    run MJX (through the ``mjx_plant`` fixture) keep JAX's default."""
    if "mjx_plant" in request.fixturenames:
        yield
        return
    with jax.numpy_rank_promotion("raise"):
        yield


@pytest.fixture(scope="session")
def mjx_plant():
    import piwan_jax as pw

    return pw.plant.make("mjx")


@pytest.fixture(scope="session")
def twin_plant():
    import piwan_jax as pw

    return pw.plant.make("jax")
