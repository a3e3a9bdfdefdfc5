"""Deprecated: renamed ``piwan_jax.disturbance_registry`` (names -> disturbance estimators)."""

from piwan_jax._compat import forward

__getattr__ = forward(__name__, "piwan_jax.disturbance_registry")
