"""Closed loops: the entry points that fly controllers.

Notation (``B`` episodes in a batch, ``P`` reference points a controller previews). The
loop's other stages live in their own modules, each importing only those below it:
``control.types`` (the interface types and the ``Controller`` protocol),
``loop.scenarios`` (``Scenario``, what one episode is), ``control.flatness`` (the flatness
baseline), ``control.mpc_controller`` (``MPCController``), ``control.controllers`` (a name resolved
to a ``ControllerSpec``, then built), ``sim.sensing.with_sensing`` (the sensing wiring) and
``loop.episode`` (one batched ``lax.scan`` over an episode).

This module holds ``run`` (a batch of scenarios, sharded over devices), ``fly`` (the
flatness baseline), ``track`` (one MPC episode) and ``track_many`` (a batch), and
``FlightSettings``. ``learn.tuning`` differentiates through ``loop.episode`` itself. The
MPC benchmark closes the same loop around the nominal model: ``plant.make("nominal")``.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import numpy as np

from piwan_jax.base import defaults, graphs, hosts, pytrees, sharding
from piwan_jax.control import controllers, registry
from piwan_jax.control import mpc as mpc_lib
from piwan_jax.control.config import ControllerSettings
from piwan_jax.control.flatness import (
    FeedbackGains,
    flatness_controller,
)
from piwan_jax.control.types import (
    Hooks,
)
from piwan_jax.estimators import disturbance as disturbance_lib
from piwan_jax.loop.episode import (
    FlightResult,
    episode_fn,
    episode_jit,
)
from piwan_jax.loop.scenarios import (
    scenario,
    stack_scenarios,
)
from piwan_jax.model import wind as wind_lib
from piwan_jax.sim import plant as plant_lib
from piwan_jax.sim import sensing as sensing_lib
from piwan_jax.sim.sensing import with_sensing


@dataclasses.dataclass(frozen=True)
class FlightSettings(ControllerSettings):
    """How a set of flights is flown: the controller's settings
    (``config.ControllerSettings``: models, reference, actuator model, weights, sensing)
    and the flights' own, validated once. The one bundle that ``track``, ``track_many``,
    the sweeps of ``evaluate``, ``tuning.flown_rmse`` and the ``piwan`` command pass around."""

    plant: Any = None  # a plant.Plant; None: plant.make() (MJX)
    seconds: float | None = None  # episode length (None: each trajectory's duration)
    progress: bool = True  # a progress bar per controller
    sensing_seeds: tuple[int, ...] = (0,)  # every cell flies once per seed

    def __post_init__(self):
        super().__post_init__()
        seeds = tuple(check_seed(s) for s in self.sensing_seeds)
        if not seeds:
            raise ValueError("sensing_seeds needs at least one seed")
        object.__setattr__(self, "sensing_seeds", seeds)

    @property
    def profile(self) -> sensing_lib.Sensing:
        return sensing_lib.resolve(self.sensing)

    @property
    def profile_name(self) -> str:
        return self.profile.profile

    def on_plant(self) -> plant_lib.Plant:
        """The plant the flights fly on (MJX when none was given)."""
        return self.plant or plant_lib.make()


def episode_steps(duration: float, control_dt: float, seconds: float | None = None) -> int:
    """Number of control steps of an episode (``seconds`` overrides the trajectory length)."""
    length = duration if seconds is None else seconds
    if not np.isfinite(length) or length <= 0:
        raise ValueError(f"seconds must be a positive duration, got {seconds}")
    return max(1, int(round(length / control_dt)))


def _first(result: FlightResult) -> FlightResult:
    return pytrees.index(result, 0)


def run(
    plant, controller, scenarios, *, seconds=None, hooks: Hooks | None = None, sensing=None,
    devices=None,
):  # fmt: skip
    """Fly ``scenarios`` with ``controller`` in one jitted, batched episode.

    Args:
      plant: a ``plant.Plant``.
      controller: any ``types.Controller`` (``Flatness``, ``MPCController``, yours).
      scenarios: a list of ``B`` ``Scenario``; the episode lasts the longest trajectory's
        duration, or ``seconds``.
      hooks: the step's ``Hooks`` (the paper's setting by default).
      sensing: a profile name, ``sensing.Sensing`` or dict instead of ``hooks``: its hooks
        and its onboard settings applied by the controller (``sensing.with_sensing``);
        each scenario's seed draws its noise.
      devices: split the batch over these along a ``"batch"`` mesh (default all, every
        process's when several joined (``piwan_jax.base.hosts``); padded to a multiple of the
        device count by repeating the last scenario, the padding dropped).

    Returns:
      A ``FlightResult`` with a leading batch axis ``(B, ...)``, whole on every process.
    """
    scenarios = list(scenarios)
    if not scenarios:
        raise ValueError("run needs at least one scenario")
    if sensing is not None:
        if hooks is not None:
            raise ValueError("give run either sensing= or hooks=, not both")
        controller, hooks = with_sensing(plant, controller, sensing)
    hooks = Hooks() if hooks is None else hooks
    duration = max(float(s.trajectory.duration) for s in scenarios)
    steps = episode_steps(duration, plant.params.control_dt, seconds)
    n = len(scenarios)
    mesh = sharding.batch_mesh(devices)
    pad = sharding.padded(n, mesh) - n
    batch = sharding.shard_leading(stack_scenarios(scenarios + scenarios[-1:] * pad), mesh)
    plant, controller = sharding.replicate((plant, controller), mesh)
    if graphs.directory() is not None and mesh.size == 1:
        # A stored graph skips tracing on a second run (the piwan command enables it).
        fn = episode_fn(steps, hooks, type(controller))
        static = (steps, hooks, type(controller).__qualname__)
        result = graphs.call("episode", fn, (plant, controller, batch), static=static)
    else:
        result = episode_jit(plant, controller, batch, steps=steps, hooks=hooks)
    result = hosts.gather(result)  # over several processes: every one gets the whole batch
    return jax.tree.map(lambda a: a[:n], result) if pad else result


def fly(
    trajectory,
    wind: wind_lib.Wind | None = None,
    *,
    plant: plant_lib.Plant | None = None,
    mass_scale=1.0,
    drag_scale=1.0,
    seconds: float | None = None,
    gains: FeedbackGains | None = None,
) -> FlightResult:
    """Fly ``trajectory`` in ``wind`` on ``plant`` (MJX by default) with the flatness
    baseline (``flatness.Flatness``) for ``seconds``; ``mass_scale`` and ``drag_scale`` as
    for ``track``. ``gains=FeedbackGains(0, 0, 0)`` gives pure feed-forward, which shows how
    far wind pushes the vehicle off when nothing corrects it."""
    plant = plant or plant_lib.make()
    sc = scenario(trajectory, wind, mass_scale=mass_scale, drag_scale=drag_scale)
    ctrl = flatness_controller(plant, gains)
    return _first(run(plant, ctrl, [sc], seconds=seconds, devices=jax.local_devices()[:1]))


# Over 80 lines, one of three: its docstring is the reference of every keyword a flight takes.
def track(
    controller: str,
    trajectory,
    wind: wind_lib.Wind | None = None,
    *,
    plant: plant_lib.Plant | None = None,
    mpc: mpc_lib.MPC | None = None,
    mass_scale=1.0,
    drag_scale=1.0,
    seconds: float | None = None,
    correction=None,
    estimator: disturbance_lib.Estimator | None = None,
    models_dir=None,
    t0=0.0,
    x0_offset=None,
    reference: str = defaults.DEFAULT_REFERENCE,
    actuator_model: str = defaults.DEFAULT_ACTUATOR_MODEL,
    sensing=defaults.DEFAULT_SENSING,
    sensing_seed: int = 0,
    weights="tuned",
    moment_estimate: str = "best",
    settings: FlightSettings | None = None,
) -> FlightResult:
    """Fly ``trajectory`` in ``wind`` with ``controller`` on the plant (MJX by default).

    One jitted ``lax.scan`` over the episode; a second call with other winds, trajectories of
    the same kind or scales reuses the compiled graph.

    Args:
      controller: a name of ``defaults.CONTROLLERS`` or a model directory.
      trajectory: a trajectory, a name or ``"module:function"``.
      wind: a ``Wind``, ``None`` (still air) or ``(vx, vy[, vz])`` m/s.
      plant: the plant (``plant.make()``, MJX, by default).
      mpc: the optimiser (``default_mpc(plant)`` by default).
      mass_scale, drag_scale: ``()`` the plant's mass and drag over the nominal.
      seconds: the episode's length (the trajectory's duration by default).
      correction: ``(3,)`` m/s^2, a constant acceleration added to the MPC's nominal model
        (zero by default), e.g. to study a disturbance term or differentiate through it.
      estimator: overrides the controller's disturbance estimator
        (``controllers.make_estimator``), e.g. to change ``N_T`` or ``Λ``.
      models_dir: where named variants are loaded from (``layout.checkpoint_root``).
      t0: ``()`` s, the start time on the trajectory.
      x0_offset: ``(10,)`` the start state's offset from the reference (see ``Scenario``).
      reference: ``"aware"`` (default) or ``"paper"`` (see ``MPCController``).
      actuator_model: the MPC predicts through the plant's actuators, the rotors' lag and
        the body-rate loop (``dynamics.ActuatedDynamics``): ``"off"``, ``"on"`` or
        ``"best"`` (default), the controller's better setting on the training cells
        (``settings_files.best_actuator``; off with ``weights="paper"``).
      sensing: a profile name (``sensing.PROFILE_NAMES``), a ``sensing.Sensing`` or a dict
        of its parameters.
      sensing_seed: draws the profile's noise.
      weights: the MPC's weights, ``"tuned"`` (default), ``"paper"`` or an ``mpc.Weights``.
      moment_estimate: the moment on the body estimated online from the gyro and the rate
        loop's integrator, held in the actuator model's rate dynamics (``estimators.moment``;
        with the actuator model only): ``"best"`` (default: where it flew the training
        cells better, ``moment.json``), ``"on"`` or ``"off"``.
      settings: a ``FlightSettings`` instead of ``plant``, ``seconds``, ``models_dir``,
        ``reference``, ``actuator_model``, ``sensing``, ``sensing_seed``, ``weights`` and
        ``moment_estimate``.

    Returns:
      A ``FlightResult`` of one episode: ``rmse ()``, ``positions (N, 3)``, ...; its
      ``spec`` is the controller as resolved (``spec.record()``).
    """
    registry.check(controller)  # before a plant is made
    given, weights = _weights_given(weights)
    settings = FlightSettings.merge(
        settings, plant=plant, seconds=seconds, models_dir=models_dir, reference=reference,
        actuator_model=actuator_model, sensing=sensing, sensing_seeds=(check_seed(sensing_seed),),
        weights=weights, moment_estimate=moment_estimate,
    )  # fmt: skip
    plant = settings.on_plant()
    spec = controllers.resolve(controller, plant, settings=settings)
    ctrl = controllers.build(
        spec, plant, mpc=mpc, estimator=estimator, correction=correction, weights=given
    )
    sc = scenario(
        trajectory, wind, mass_scale=mass_scale, drag_scale=drag_scale, t0=t0,
        x0_offset=x0_offset, seed=settings.sensing_seeds[0],
    )  # fmt: skip
    result = run(
        plant, ctrl, [sc], seconds=settings.seconds, sensing=settings.profile,
        devices=jax.local_devices()[:1],
    )  # fmt: skip
    return _first(result).replace(spec=spec)


def _weights_given(weights):
    """``(an mpc.Weights to fly or None, the weights setting)``."""
    if isinstance(weights, mpc_lib.Weights):
        return weights, "tuned"
    return None, weights


def check_seed(seed) -> int:
    """``seed`` as an int if it is a whole number >= 0 (a sensing seed), else ``ValueError``."""
    if isinstance(seed, bool) or int(seed) != seed or seed < 0:
        raise ValueError(f"sensing seed must be a non-negative whole number, got {seed!r}")
    return int(seed)


def track_many(
    controller: str,
    trajectories,
    winds,
    *,
    plant: plant_lib.Plant | None = None,
    mpc: mpc_lib.MPC | None = None,
    mass_scales=None,
    drag_scales=None,
    x0_offsets=None,
    seconds: float | None = None,
    estimator: disturbance_lib.Estimator | None = None,
    devices=None,
    models_dir=None,
    reference: str = defaults.DEFAULT_REFERENCE,
    actuator_model: str = defaults.DEFAULT_ACTUATOR_MODEL,
    sensing=defaults.DEFAULT_SENSING,
    sensing_seeds=None,
    weights="tuned",
    moment_estimate: str = "best",
    settings: FlightSettings | None = None,
) -> FlightResult:
    """``track`` over a batch of ``B`` episodes in one graph.

    Args:
      controller: a name of ``defaults.CONTROLLERS`` or a model directory.
      trajectories: ``B`` trajectories (objects, names or ``"module:function"``).
      winds: ``B`` winds (``Wind`` or ``(vx, vy[, vz])`` m/s).
      plant, mpc, seconds, estimator, models_dir, reference, actuator_model, sensing,
        weights, moment_estimate: as for ``track``.
      mass_scales, drag_scales: ``(B,)`` (ones by default).
      x0_offsets: ``(B, 10)`` each episode's start offset from its reference (see
        ``Scenario``; zeros by default).
      devices: split the batch over these (default all, see ``run``).
      sensing_seeds: ``B`` seeds of the profile's noise (zeros by default).
      settings: a ``FlightSettings`` instead of the flight's keywords (its
        ``sensing_seeds`` unused: one seed per episode is ``sensing_seeds=``).

    Returns:
      A ``FlightResult`` whose every field has a leading batch axis ``(B, ...)``; its
      ``spec`` the controller as resolved.
    """
    registry.check(controller)  # before a plant is made
    given, weights = _weights_given(weights)
    settings = FlightSettings.merge(
        settings, plant=plant, seconds=seconds, models_dir=models_dir, reference=reference,
        actuator_model=actuator_model, sensing=sensing, weights=weights,
        moment_estimate=moment_estimate,
    )  # fmt: skip
    trajectories, winds = list(trajectories), list(winds)
    n = len(trajectories)
    if n == 0 or len(winds) != n:
        raise ValueError(
            f"track_many needs equally many trajectories and winds (>= 1), got {n} and {len(winds)}"
        )
    mass_scales = np.ones(n) if mass_scales is None else np.asarray(mass_scales, dtype=float)
    drag_scales = np.ones(n) if drag_scales is None else np.asarray(drag_scales, dtype=float)
    for name, values in (("mass_scales", mass_scales), ("drag_scales", drag_scales)):
        if values.shape != (n,):
            raise ValueError(f"{name} must have one value per episode ({n}), got {values.shape}")
    offsets = [None] * n if x0_offsets is None else list(x0_offsets)
    if len(offsets) != n:
        raise ValueError(f"x0_offsets must have one offset per episode ({n}), got {len(offsets)}")
    seeds = [0] * n if sensing_seeds is None else [check_seed(s) for s in sensing_seeds]
    if len(seeds) != n:
        raise ValueError(f"sensing_seeds must have one seed per episode ({n}), got {len(seeds)}")
    scenarios = [
        scenario(t, w, mass_scale=m, drag_scale=d, x0_offset=o, seed=s)
        for t, w, m, d, o, s in zip(
            trajectories, winds, mass_scales, drag_scales, offsets, seeds, strict=True
        )
    ]
    plant = settings.on_plant()
    spec = controllers.resolve(controller, plant, settings=settings)
    ctrl = controllers.build(spec, plant, mpc=mpc, estimator=estimator, weights=given)
    result = run(
        plant, ctrl, scenarios, seconds=settings.seconds, sensing=settings.profile,
        devices=devices,
    )  # fmt: skip
    return result.replace(spec=spec)
