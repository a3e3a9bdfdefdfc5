"""Deprecated: renamed ``piwan_jax.disturbance`` (the disturbance estimator)."""

from piwan_jax._compat import forward

__getattr__ = forward(__name__, "piwan_jax.disturbance")
