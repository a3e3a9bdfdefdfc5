"""Former home of the dataset format and of data collection, kept so that code written
against it keeps working: the format and windows are in ``piwan_jax.dataset``, flying the
grid in ``piwan_jax.collect``. Nothing in the library imports this module."""

from piwan_jax.collect import CollectConfig, collect
from piwan_jax.dataset import (
    ARRAYS as _ARRAYS,
)
from piwan_jax.dataset import (
    FORMAT,
    Dataset,
    all_windows,
    digest,
    load,
    save,
    split,
    window_at,
)
from piwan_jax.io import progress_bar

__all__ = [
    "FORMAT",
    "CollectConfig",
    "Dataset",
    "_ARRAYS",
    "all_windows",
    "collect",
    "digest",
    "load",
    "progress_bar",
    "save",
    "split",
    "window_at",
]
