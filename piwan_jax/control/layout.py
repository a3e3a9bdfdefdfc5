"""Where a named controller's model lives: the one lookup rule of every command and API call.

A root is found first:

1. ``models_dir`` (``--models DIR`` on the command line) when given;
2. else ``$PIWAN_CHECKPOINTS`` when set;
3. else the shipped models (the repository's ``checkpoints/``; ``./checkpoints`` when the
   package was installed without them).

The library reads ``$PIWAN_CHECKPOINTS`` but never writes it: a directory is passed, not set.

Within a root, a model is found by the plant's aerodynamics, its body-rate loop and the
sensing profile together (``find``): ``<root>/<aero>/<rate loop>/<profile>/<model>``, the
first that exists of

1. the model of all three (``full/pid/mocap/pi-wan``; the ``basic``, ``p`` and ``ideal``
   levels are not written: ``mocap/pi-wan``, ``full/pi-wan``, ``pid/pi-wan``, ``pi-wan``;
   the PID, the default plant's loop since issue 46, has its level because the P loop's
   models were shipped before it existed);
2. the aerodynamics' ideal-sensing model of the rate loop (``full/pid/pi-wan``);
3. the profile's model of the basic plant with the rate loop (``pid/mocap/pi-wan``), then
   that rate loop's root model (``pid/pi-wan``);
4. the same four for the P rate loop (``full/mocap/pi-wan``, ``full/pi-wan``,
   ``mocap/pi-wan``, ``pi-wan``: every model trained before the PID existed),

with a notice (``base.notices``) whenever it is not the first. A trainer writes to the first
(``model_path``). The settings files of a root are ``control.settings_files``'.
"""

from __future__ import annotations

import os
from pathlib import Path

from piwan_jax.base import defaults, notices


def shipped_root() -> Path:
    """The shipped models: the repository's ``checkpoints/``, else ``./checkpoints``."""
    shipped = Path(__file__).resolve().parents[2] / "checkpoints"
    return shipped if shipped.is_dir() else Path.cwd() / "checkpoints"


def checkpoint_root(models_dir=None) -> Path:
    """Where named variants are loaded from (see the module's rule)."""
    if models_dir is not None and str(models_dir) != "":
        return Path(models_dir)
    env = os.environ.get(defaults.CHECKPOINTS_ENV)
    if env:
        return Path(env)
    return shipped_root()


def model_path(
    root,
    model: str,
    profile: str = defaults.DEFAULT_SENSING,
    aero: str = defaults.DEFAULT_AERO,
    rate_loop: str = defaults.DEFAULT_RATE_LOOP,
) -> Path:
    """Where ``model`` of ``profile``, ``aero`` and ``rate_loop`` lives in a root, the first
    level of the lookup rule (``<root>[/<aero>][/pid][/<profile>]/<model>``); where a
    trainer writes it."""
    return Path(root).joinpath(*levels(aero, profile, rate_loop), model)


def levels(
    aero: str, profile: str = defaults.DEFAULT_SENSING, rate_loop: str = defaults.DEFAULT_RATE_LOOP
) -> tuple[str, ...]:
    """The sub-directories of a root for ``aero``, ``rate_loop`` and ``profile`` (none for
    the defaults): the models' and the collected datasets' (``data/full/pid/test.npz``)."""
    return tuple(
        level
        for level, default in (
            (aero, defaults.DEFAULT_AERO), (rate_loop, defaults.UNWRITTEN_RATE_LOOP),
            (profile, defaults.DEFAULT_SENSING),
        )
        if level != default
    )  # fmt: skip


def find(
    model: str,
    models_dir=None,
    profile: str = defaults.DEFAULT_SENSING,
    aero: str = defaults.DEFAULT_AERO,
    rate_loop: str = defaults.DEFAULT_RATE_LOOP,
    taken: list | None = None,
) -> Path:
    """The directory of ``model`` in ``checkpoint_root(models_dir)`` for a sensing
    ``profile``, the plant's aerodynamics ``aero`` and its rate loop ``rate_loop``, by the
    module's rule: a notice (collected in ``taken``) when it falls back; the first level
    when none exists (the caller's error says what to do)."""
    root = checkpoint_root(models_dir)
    levels = [
        (r, a, p)
        for r in dict.fromkeys((rate_loop, defaults.UNWRITTEN_RATE_LOOP))
        for a in dict.fromkeys((aero, defaults.DEFAULT_AERO))
        for p in dict.fromkeys((profile, defaults.DEFAULT_SENSING))
    ]
    found = [model_path(root, model, p, a, r) for r, a, p in levels]
    chosen = next((d for d in found if d.is_dir()), found[-1])
    if chosen != found[0] and chosen.is_dir():
        asked = (profile, f"{aero}-aero", f"{rate_loop}-rate-loop")
        wanted = " ".join(w for w in asked if w not in ("ideal", "basic-aero", "p-rate-loop"))
        notices.notice(f"notice: no {wanted} model of {model} in {root}; using {chosen}", taken)
    return chosen


def plant_keys(params) -> dict:
    """``{"aero": ..., "rate_loop": ...}`` of a vehicle's parameters
    (``vehicle.QuadParams``): the plant's levels of the lookup rule, as keywords."""
    return {"aero": params.aero, "rate_loop": params.rate_loop}
