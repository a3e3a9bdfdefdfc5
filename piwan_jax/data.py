"""Data collection and dataset files: Nom-MPC flying the plant over a wind grid.

A dataset holds whole episodes, one row per control step: the state and input, the plant's
true linear acceleration over the step (the label) and the nominal model's ``v'``. Training
windows ``(T, 11)`` of ``[q, v, u]`` are cut on device from these arrays (``window_at``), so
the file stays small and no window is ever copied on the host.

Files: ``NAME.npz`` (arrays) plus ``NAME.json`` (grid, trajectories, plant parameters, seed,
package version, the arrays' SHA-256), both written atomically (temporary file, then rename).
"""

from __future__ import annotations

import dataclasses
import hashlib
import io as _io
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from piwan_jax import closed_loop, models, nominal, trajectories
from piwan_jax import io as io_lib
from piwan_jax import plant as plant_lib
from piwan_jax import wind as wind_lib

FORMAT = 1


@dataclasses.dataclass(frozen=True)
class CollectConfig:
    """What ``collect`` flies (static, JSON-serialisable)."""

    wind_x: tuple[float, ...] = (0.0, 2.0, 4.0, 6.0)  # m/s; 5 m/s stays an unseen speed
    wind_y: tuple[float, ...] = (-3.0, 0.0, 3.0)  # m/s
    trajectories: tuple[str, ...] = trajectories.TRAINING
    gust: float = 0.0  # Dryden sigma in m/s (0: steady wind)
    seconds: float = 20.0
    backend: str = "mjx"
    seed: int = 0
    chunk: int = 12  # episodes per compiled batch (one progress-bar tick each)

    def __post_init__(self):
        for name in ("wind_x", "wind_y", "trajectories"):
            object.__setattr__(self, name, tuple(getattr(self, name)))
        if not self.wind_x or not self.wind_y or not self.trajectories:
            raise ValueError("the wind grid and the trajectory list must not be empty")
        for v in self.wind_x + self.wind_y:
            if not np.isfinite(v) or abs(v) > 15.0:
                raise ValueError(f"wind components must be finite and within 15 m/s, got {v}")
        for name in self.trajectories:
            trajectories.get(name)  # raises a ValueError naming the choices
        if self.backend not in ("mjx", "jax"):
            raise ValueError(f"backend must be 'mjx' or 'jax', got {self.backend!r}")
        if not self.gust >= 0 or not self.seconds > 0 or self.chunk < 1:
            raise ValueError("gust must be >= 0, seconds > 0 and chunk >= 1")

    def episodes(self) -> list[tuple[str, tuple[float, float, float]]]:
        """(trajectory name, wind mean) of every episode, trajectory-major."""
        return [
            (name, (float(vx), float(vy), 0.0))
            for name in self.trajectories
            for vx in self.wind_x
            for vy in self.wind_y
        ]

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


@struct.dataclass
class Dataset:
    """Episodes of closed-loop flight, one row per control step."""

    states: jax.Array  # (E, N, 10) state at the start of each step
    inputs: jax.Array  # (E, N, 4) applied u
    accel: jax.Array  # (E, N, 3) true mean v' over the step (the label)
    nominal: jax.Array  # (E, N, 3) nominal model's v' at (x, u)
    wind: jax.Array  # (E, N, 3) wind velocity at each step
    episode_wind: jax.Array  # (E, 3) mean wind of each episode
    names: tuple[str, ...] = struct.field(pytree_node=False, default=())  # (E,) trajectory
    meta: str = struct.field(pytree_node=False, default="{}")  # JSON sidecar content

    @property
    def num_episodes(self) -> int:
        return self.states.shape[0]

    @property
    def steps(self) -> int:
        return self.states.shape[1]

    def features(self) -> jax.Array:
        """``[q, v, u]`` ``(E, N, 11)``."""
        return models.features(self.states, self.inputs)

    def select(self, episodes) -> Dataset:
        """The episodes at ``episodes`` (indices)."""
        idx = np.asarray(episodes, dtype=int)
        picked = jax.tree.map(lambda a: a[idx], self)
        return picked.replace(names=tuple(self.names[i] for i in idx))


def _episode_arrays(result: closed_loop.FlightResult):
    nom = jax.vmap(jax.vmap(nominal.accel))(result.states, result.inputs)
    return result.states, result.inputs, result.accel, nom, result.wind


def collect(
    config: CollectConfig | None = None, *, plant=None, mpc=None, progress: bool = True
) -> Dataset:
    """Fly Nom-MPC over the grid of ``config`` on the plant; one vmapped sweep per chunk."""
    config = CollectConfig() if config is None else config
    plant = plant or plant_lib.make(config.backend)
    mpc = mpc or closed_loop.default_mpc(plant)
    plan = config.episodes()
    winds = []
    for i, (_, mean) in enumerate(plan):
        if config.gust > 0:
            winds.append(wind_lib.dryden(mean, config.gust, seed=config.seed * 100_003 + i))
        else:
            winds.append(wind_lib.constant(*mean))
    parts = []
    chunks = range(0, len(plan), config.chunk)
    bar = progress_bar(len(plan), "collect", progress)
    for start in chunks:
        names = [n for n, _ in plan[start : start + config.chunk]]
        ws = winds[start : start + config.chunk]
        pad = config.chunk - len(names)  # equal batch sizes share one compiled graph
        trajs = [trajectories.get(n) for n in names] + [trajectories.get(names[-1])] * pad
        result = closed_loop.track_many(
            "nom", trajs, ws + [ws[-1]] * pad, plant=plant, mpc=mpc, seconds=config.seconds
        )
        arrays = [np.asarray(a)[: len(names)] for a in _episode_arrays(result)]
        parts.append(arrays)
        bar.update(len(names))
    bar.close()
    states, inputs, accel, nom, wind = (np.concatenate(p) for p in zip(*parts, strict=True))
    meta = {
        "format": FORMAT,
        "kind": "collect",
        "config": config.to_dict(),
        "plant": dataclasses.asdict(plant.params),
        "mpc": {"horizon": mpc.horizon, "dt": mpc.dt, "iterations": mpc.iterations},
        "version": _version(),
    }
    return Dataset(
        states=jnp.asarray(states),
        inputs=jnp.asarray(inputs),
        accel=jnp.asarray(accel),
        nominal=jnp.asarray(nom),
        wind=jnp.asarray(wind),
        episode_wind=jnp.asarray([m for _, m in plan], dtype=jnp.float32),
        names=tuple(n for n, _ in plan),
        meta=json.dumps(meta, sort_keys=True),
    )


def progress_bar(total: int, desc: str, enabled: bool, unit: str = "episode"):
    if enabled:
        try:
            from tqdm.auto import tqdm

            return tqdm(total=total, desc=desc, unit=unit, leave=False)
        except ImportError:  # pragma: no cover - tqdm is a dependency
            pass

    class _Silent:
        def update(self, n):
            pass

        def close(self):
            pass

    return _Silent()


def _version() -> str:
    from piwan_jax import __version__

    return __version__


_ARRAYS = ("states", "inputs", "accel", "nominal", "wind", "episode_wind")


def save(dataset: Dataset, path) -> Path:
    """Write ``path`` (``.npz``) and its ``.json`` sidecar atomically; returns the npz path."""
    path = Path(path)
    if path.suffix != ".npz":
        path = path.with_suffix(".npz")
    path.parent.mkdir(parents=True, exist_ok=True)
    buf = _io.BytesIO()
    arrays = {k: np.asarray(getattr(dataset, k)) for k in _ARRAYS}
    np.savez_compressed(buf, names=np.asarray(dataset.names), **arrays)
    blob = buf.getvalue()
    meta = json.loads(dataset.meta)
    meta.update(
        sha256=hashlib.sha256(blob).hexdigest(),
        episodes=dataset.num_episodes,
        steps=dataset.steps,
        names=list(dataset.names),
    )
    with io_lib.atomic_path(path) as tmp:
        Path(tmp).write_bytes(blob)
    io_lib.write_text(path.with_suffix(".json"), json.dumps(meta, indent=1, sort_keys=True))
    return path


def load(path) -> Dataset:
    """Read a dataset written by ``save`` (or ``piwan collect`` / ``piwan import-csv``)."""
    path = Path(path)
    if path.suffix != ".npz":
        path = path.with_suffix(".npz")
    if not path.is_file():
        raise ValueError(f"no dataset at {path}: run `piwan collect --out {path}` first")
    sidecar = path.with_suffix(".json")
    meta = json.loads(sidecar.read_text()) if sidecar.is_file() else {}
    blob = path.read_bytes()
    if meta.get("sha256") and meta["sha256"] != hashlib.sha256(blob).hexdigest():
        raise ValueError(f"{path} does not match the checksum in {sidecar}: the file is corrupt")
    if meta.get("format", FORMAT) > FORMAT:
        raise ValueError(f"{path} has format {meta['format']}; this piwan_jax reads {FORMAT}")
    try:
        with np.load(_io.BytesIO(blob)) as z:
            arrays = {k: jnp.asarray(z[k]) for k in _ARRAYS}
            names = tuple(str(n) for n in z["names"])
    except (OSError, KeyError, ValueError) as err:
        raise ValueError(f"{path} is not a piwan_jax dataset ({err})") from err
    return Dataset(**arrays, names=names, meta=json.dumps(meta, sort_keys=True))


def digest(dataset: Dataset) -> str:
    """SHA-256 of the dataset's arrays (what checkpoints record as their data)."""
    h = hashlib.sha256()
    for k in _ARRAYS:
        h.update(np.ascontiguousarray(np.asarray(getattr(dataset, k))).tobytes())
    return h.hexdigest()


def split(dataset: Dataset, val_fraction: float = 0.2, seed: int = 0):
    """(train, validation) by episode: no window of a validation episode is trained on."""
    e = dataset.num_episodes
    n_val = max(1, int(round(val_fraction * e))) if e > 1 else 0
    order = np.random.default_rng(seed).permutation(e)
    val, train = np.sort(order[:n_val]), np.sort(order[n_val:])
    return dataset.select(train), dataset.select(val) if n_val else None


def window_at(feats: jax.Array, episode, step, window: int) -> jax.Array:
    """The history window ``(T, 11)`` ending at ``step`` (inclusive) of ``episode``."""
    return jax.lax.dynamic_slice(
        feats, (episode, step - window + 1, 0), (1, window, feats.shape[-1])
    )[0]


def all_windows(dataset: Dataset, window: int):
    """Every window of the dataset: ``(windows (M, T, 11), labels (M, 3), nominal (M, 3),
    episode (M,))``, for evaluation."""
    feats = dataset.features()
    e, n = dataset.num_episodes, dataset.steps
    if n < window:
        raise ValueError(f"episodes of {n} steps are shorter than the window {window}")
    ep, st = np.meshgrid(np.arange(e), np.arange(window - 1, n), indexing="ij")
    ep, st = jnp.asarray(ep.ravel()), jnp.asarray(st.ravel())
    wins = jax.jit(jax.vmap(lambda a, b: window_at(feats, a, b, window)))(ep, st)
    return wins, dataset.accel[ep, st], dataset.nominal[ep, st], ep
