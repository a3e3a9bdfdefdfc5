"""Datasets: the file format, episode splits and history windows (no control code).

A dataset holds whole episodes, one row per control step: the state and input, the plant's
true linear acceleration over the step (the label) and the nominal model's ``v'``. Training
windows ``(T, 11)`` of ``[q, v, u]`` are cut on device from these arrays (``window_at``), so
the file stays small and no window is ever copied on the host. ``Dataset.control_dt`` is the
period of its rows; training spaces its physics-informed samples at that period.

Files: ``NAME.npz`` holds the arrays *and* its own metadata (the authority), ``NAME.json`` a
readable copy of that metadata plus the npz's SHA-256. Each is written atomically (temporary
file, then rename), the npz first. A reader takes the metadata from the npz; a sidecar whose
checksum does not match the npz is a copy from before (or after) a write in progress and is
ignored, so a reader always sees one consistent version, the old or the new, never a
mismatched pair.
"""

from __future__ import annotations

import hashlib
import io as _io
import json
import zipfile
import zlib
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from piwan_jax.base import defaults, pytrees
from piwan_jax.base import io as io_lib
from piwan_jax.model import networks as models

FORMAT = 1
ARRAYS = ("states", "inputs", "accel", "nominal", "wind", "episode_wind")
# Present when the data were flown under a sensing profile: the plant's true values, for
# evaluation only (training reads ``states`` and ``accel``, what a user would have).
TRUTH_ARRAYS = ("true_states", "true_accel")
# Present in imported flight logs that carry the logged controller's position set-point.
OPTIONAL_ARRAYS = (*TRUTH_ARRAYS, "setpoint")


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
    meta: str = struct.field(pytree_node=False, default="{}")  # JSON metadata
    control_dt: float = struct.field(pytree_node=False, default=defaults.CONTROL_DT)  # s/row
    true_states: jax.Array | None = None  # (E, N, 10) the plant's state, when states are estimates
    true_accel: jax.Array | None = None  # (E, N, 3) the plant's mean v', when accel is measured
    setpoint: jax.Array | None = None  # (E, N, 3) a log's position set-point, NaN where none

    @property
    def label_truth(self) -> jax.Array:
        """The true acceleration ``(E, N, 3)``: what every model is scored against."""
        return self.accel if self.true_accel is None else self.true_accel

    @property
    def aero(self) -> str:
        """The plant aerodynamics the data was flown under (``"basic"`` where the sidecar
        does not say: every dataset before ``aero`` existed, and imported flight logs)."""
        return str(json.loads(self.meta or "{}").get("aero", "basic"))

    @property
    def rate_loop(self) -> str:
        """The plant's body-rate loop the data was flown under (``"p"`` where the sidecar
        does not say: every dataset before the PID existed, and imported flight logs)."""
        return str(json.loads(self.meta or "{}").get("rate_loop", "p"))

    @property
    def is_log(self) -> bool:
        """Imported from a flight log (``piwan import``), not flown on the simulated plant: it
        has no simulated rate loop to check, and is scored against the level-less models."""
        return str(json.loads(self.meta or "{}").get("kind", "")).startswith("import")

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


def version() -> str:
    """The package version, recorded in every file this package writes."""
    return defaults.VERSION


def concatenate(parts) -> Dataset:
    """The episodes of several datasets of one control period and episode length, in order
    (the metadata of the first)."""
    parts = list(parts)
    if len({p.control_dt for p in parts}) != 1 or len({p.steps for p in parts}) != 1:
        raise ValueError("datasets to concatenate must share the control period and length")
    cat = {k: jnp.concatenate([getattr(p, k) for p in parts]) for k in ARRAYS}
    for k in OPTIONAL_ARRAYS:
        present = [getattr(p, k) is not None for p in parts]
        if any(present) and not all(present):
            raise ValueError(f"datasets to concatenate must all have {k} or none")
        if all(present):
            cat[k] = jnp.concatenate([getattr(p, k) for p in parts])
    names = tuple(n for p in parts for n in p.names)
    return Dataset(**cat, names=names, meta=parts[0].meta, control_dt=parts[0].control_dt)


def _npz_path(path) -> Path:
    path = Path(path)
    return path if path.suffix == ".npz" else path.with_suffix(".npz")


def save(dataset: Dataset, path) -> Path:
    """Write ``path`` (``.npz``, with its metadata inside) and the ``.json`` copy, each
    atomically, the npz first (see the module notes); returns the npz path."""
    path = _npz_path(path)
    meta = json.loads(dataset.meta)
    meta.update(
        format=meta.get("format", FORMAT),
        control_dt=float(dataset.control_dt),
        episodes=dataset.num_episodes,
        steps=dataset.steps,
        names=list(dataset.names),
    )
    buf = _io.BytesIO()
    arrays = {k: np.asarray(getattr(dataset, k)) for k in ARRAYS}
    for k in OPTIONAL_ARRAYS:
        if getattr(dataset, k) is not None:
            arrays[k] = np.asarray(getattr(dataset, k))
    np.savez_compressed(
        buf, names=np.asarray(dataset.names), meta=np.asarray(json.dumps(meta, sort_keys=True)),
        **arrays,
    )  # fmt: skip
    blob = buf.getvalue()
    io_lib.write_bytes(path, blob)
    sidecar = dict(meta, sha256=hashlib.sha256(blob).hexdigest())
    io_lib.write_text(path.with_suffix(".json"), json.dumps(sidecar, indent=1, sort_keys=True))
    return path


def load(path) -> Dataset:
    """Read a dataset written by ``save`` (or ``piwan collect`` / ``piwan import-csv``)."""
    path = _npz_path(path)
    if not path.is_file():
        raise ValueError(f"no dataset at {path}: run `piwan collect --out {path}` first")
    blob = path.read_bytes()
    try:
        with np.load(_io.BytesIO(blob)) as z:
            arrays = {k: pytrees.array(z[k]) for k in ARRAYS}
            arrays.update({k: pytrees.array(z[k]) for k in OPTIONAL_ARRAYS if k in z.files})
            names = tuple(str(n) for n in z["names"])
            embedded = json.loads(str(z["meta"])) if "meta" in z.files else None
    except (OSError, KeyError, ValueError, EOFError, zipfile.BadZipFile, zlib.error) as err:
        # The npz's zip members carry CRCs: a flipped byte fails here, whatever the sidecar.
        raise ValueError(f"{path} is corrupt or not a piwan_jax dataset ({err})") from err
    sidecar_path = path.with_suffix(".json")
    sidecar = None
    if sidecar_path.is_file():
        try:
            sidecar = json.loads(sidecar_path.read_text())
        except json.JSONDecodeError:
            sidecar = None  # torn or foreign: the npz's own copy decides
    matches = sidecar is not None and sidecar.get("sha256") == hashlib.sha256(blob).hexdigest()
    if embedded is None:
        # Written before the npz carried its metadata: the sidecar must vouch for it.
        if sidecar is not None and sidecar.get("sha256") and not matches:
            raise ValueError(
                f"{path} does not match the checksum in {sidecar_path}: the file is corrupt"
            )
        meta = sidecar or {}
    else:
        # A sidecar written with this very npz (the same metadata) whose checksum differs:
        # the npz changed after it was written, even where no zip CRC covers the change (a
        # member's header). A sidecar of another dataset (a torn write) is not evidence.
        ours = sidecar is not None and {k: v for k, v in sidecar.items() if k != "sha256"} == (
            embedded
        )
        if ours and sidecar.get("sha256") and not matches:
            raise ValueError(
                f"{path} does not match the checksum in {sidecar_path}: the file is corrupt"
            )
        meta = dict(embedded, sha256=hashlib.sha256(blob).hexdigest())
    if meta.get("format", FORMAT) > FORMAT:
        raise ValueError(f"{path} has format {meta['format']}; this piwan_jax reads {FORMAT}")
    dt = float(meta.get("control_dt", meta.get("config", {}).get("dt", defaults.CONTROL_DT)))
    return Dataset(**arrays, names=names, meta=json.dumps(meta, sort_keys=True), control_dt=dt)


def digest(dataset: Dataset) -> str:
    """SHA-256 of the dataset's arrays (what checkpoints record as their data)."""
    h = hashlib.sha256()
    for k in ARRAYS:
        h.update(np.ascontiguousarray(np.asarray(getattr(dataset, k))).tobytes())
    return h.hexdigest()


def provenance(dataset: Dataset, path, command: str) -> dict:
    """What a model or coefficients file records of the data it was made from: the dataset's
    path and checksum (``digest``), the plant's aerodynamics and rate loop it was flown under, the
    package's version and the command that made it."""
    return {
        "dataset": str(path),
        "dataset_sha256": digest(dataset),
        "aero": dataset.aero,
        "rate_loop": dataset.rate_loop,
        "version": defaults.VERSION,
        "command": command,
    }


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


def all_windows(dataset: Dataset, window: int, *, truth: bool = True):
    """Every window of the dataset: ``(windows (M, T, 11), labels (M, 3), nominal (M, 3),
    episode (M,))``; labels the true acceleration (``label_truth``, for evaluation) or,
    with ``truth=False``, the recorded one (what training may use)."""
    feats = dataset.features()
    e, n = dataset.num_episodes, dataset.steps
    if n < window:
        raise ValueError(f"episodes of {n} steps are shorter than the window {window}")
    ep, st = np.meshgrid(np.arange(e), np.arange(window - 1, n), indexing="ij")
    ep, st = pytrees.array(ep.ravel()), pytrees.array(st.ravel())
    wins = jax.jit(jax.vmap(lambda a, b: window_at(feats, a, b, window)))(ep, st)
    labels = dataset.label_truth if truth else dataset.accel
    return wins, labels[ep, st], dataset.nominal[ep, st], ep
