"""Test configuration: strict JAX and a persistent compilation cache.

MJX graphs take seconds to compile on a 2-core CPU; the cache (outside the repository, so a
fresh clone on the same machine reuses it) keeps reruns of the suite fast.
"""

import os

# Most of the suite's time is XLA compiling short closed loops; LLVM's optimisation level 0
# compiles them about a fifth faster and runs them slower, a good trade for short episodes.
# Set before JAX creates its CPU backend (it reads XLA_FLAGS then); tests only.
os.environ["XLA_FLAGS"] = (
    os.environ.get("XLA_FLAGS", "") + " --xla_backend_optimization_level=0"
).strip()

import jax  # noqa: E402
import pytest  # noqa: E402

from piwan_jax import io

io.enable_compilation_cache()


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


def fresh_model(cfg, seeds: int = 1, windows=None, labels=None):
    """Freshly initialised parameters of ``cfg.spec`` for ``seeds`` seeds (leading axis) and
    a normaliser (fitted on ``windows``/``labels`` when given): what layout and file-handling
    tests need of a model, without training one."""
    from piwan_jax import models

    keys = jax.random.split(jax.random.PRNGKey(0), seeds)
    params = jax.vmap(lambda k: models.init(cfg.spec, k))(keys)
    norm = (
        models.Normalizer.identity() if windows is None else models.Normalizer.fit(windows, labels)
    )
    return params, norm
