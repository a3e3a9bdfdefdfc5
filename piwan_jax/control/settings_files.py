"""The settings files of a checkpoint root: what tuning wrote and a controller reads.

* ``dob.json`` (``observer_file``): the observer's window and gain, tuned on the training
  cells; the root's, else the shipped one with a notice (a root of another vehicle flies
  the observer tuned for the simulated one);
* ``<model>/adaptation.json`` (``adaptation_file``): a derived controller's tuned
  parameters (``pi-wan-horizon``, ``pi-wan-adaptive``; learned under ``mocap``, one file for
  every sensing profile: experiments/tune_adaptation.py);
* ``weights.json`` (``weights_file``): the MPC weights, one set per controller family
  (``registry.term_of``) with the actuator model off and one with it on, a controller's own
  where it was searched alone (``"controllers"``: pi-wan-adaptive), and each controller's
  better actuator-model setting per plant law (experiments/search_weights.py, the global
  search; experiments/tune_weights.py, the gradient tuning); on the basic plant with the PID;
* ``moment.json`` (``moment_file``): the moment observer's design (``estimators.moment``),
  chosen on the training cells (experiments/check_moment.py); the root's, else the shipped
  one;
* ``physics-dob.json`` (``physics_file``): physics-dob's identified coefficients and its
  filter settings per sensing profile (``estimators.identify`` reads and writes it; a plant
  other than ``basic`` has its own under ``<root>/<aero>/``).

Every file carries ``"format": FORMAT``; ``read`` refuses a format it does not know.
"""

from __future__ import annotations

import json
from pathlib import Path

from piwan_jax.base import defaults, notices
from piwan_jax.base import io as io_lib
from piwan_jax.control import layout

FORMAT = 1
PHYSICS_FILE = "physics-dob.json"  # ``estimators.identify.FILE``
MOMENT_FILE = "moment.json"


def read(path, what: str = "settings") -> dict:
    """A settings file's JSON (``{}`` when absent), or a ``ValueError`` naming ``what``."""
    path = Path(path)
    if not path.is_file():
        return {}
    try:
        record = json.loads(path.read_text())
    except (OSError, ValueError) as err:
        raise ValueError(f"cannot read {what} from {path}: {err}") from err
    if record.get("format", FORMAT) != FORMAT:
        raise ValueError(
            f"{path} has format {record['format']!r}; this piwan_jax reads format {FORMAT}: "
            "upgrade piwan_jax or write the file again with this one"
        )
    return record


def write(path, record: dict) -> Path:
    """Write a settings file atomically, stamped with ``FORMAT``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    out = {**record, "format": FORMAT}
    io_lib.write_text(str(path), json.dumps(out, indent=1, sort_keys=True) + "\n")
    return path


def write_controller(path, name: str, entry: dict) -> Path:
    """Merge ``entry`` as controller ``name``'s tuned parameters into the file at ``path``
    (``dob.json``, ``adaptation.json``; the other controllers' are kept)."""
    current = read(path, "tuned parameters") or {"controllers": {}}
    current.setdefault("controllers", {})[name] = entry
    return write(path, current)


def tuned(record: dict, controller: str) -> dict:
    """The tuned parameters of ``controller`` in a file's record (``{}`` when absent)."""
    return record.get("controllers", {}).get(controller, {}).get("params", {})


def observer_file(models_dir=None, taken: list | None = None) -> Path:
    """The observer's ``dob.json``: the root's, else the shipped one (with a notice)."""
    name = defaults.OBSERVER_FILE
    own, shipped = layout.checkpoint_root(models_dir) / name, layout.shipped_root() / name
    if own.is_file() or own == shipped:
        return own
    notices.notice(f"notice: no {own}; the observer flies the settings of {shipped}", taken)
    return shipped


def adaptation_file(model: str, models_dir=None) -> Path:
    """A derived controller's tuned parameters: ``adaptation.json`` in its model's directory
    (``model``) of the root."""
    return layout.checkpoint_root(models_dir) / model / defaults.ADAPTATION_FILE


def moment_file(models_dir=None) -> Path:
    """The moment observer's ``moment.json``: the root's, else the shipped one."""
    own = layout.checkpoint_root(models_dir) / MOMENT_FILE
    return own if own.is_file() else layout.shipped_root() / MOMENT_FILE


def moment_design(record: dict, path) -> dict:
    """The observer's design of a ``moment.json`` record (``{}``: the defaults), or a
    ``ValueError`` naming what is wrong."""
    design = record.get("observer", {})
    bad = [k for k, v in design.items() if not isinstance(v, (int, float)) or not v > 0]
    if bad:
        raise ValueError(f"{path}: the moment observer's {', '.join(bad)} must be positive")
    return dict(design)


def best_moment(record: dict, controller: str, aero: str = defaults.DEFAULT_AERO) -> bool:
    """Whether ``controller`` flew the training cells of ``aero``'s plant better with the
    moment estimate than without, by a ``moment.json`` record's ``controllers`` table (the
    basic plant's where ``aero`` has none); ``False`` where it has no entry."""
    tables = record.get("controllers", {})
    table = tables.get(aero) or tables.get(defaults.DEFAULT_AERO, {})
    return table.get(controller, {}).get("best") == "on"


def weights_file(models_dir=None) -> Path:
    """The MPC weights tuned through the loop: ``weights.json`` in the checkpoint root."""
    return layout.checkpoint_root(models_dir) / defaults.WEIGHTS_FILE


def physics_file(
    models_dir=None, aero: str = defaults.DEFAULT_AERO, taken: list | None = None
) -> Path:
    """``physics-dob``'s file in a checkpoint root; ``<root>/<aero>/`` holds the file of a
    plant other than ``basic`` (the root's, with a notice, where it has none)."""
    root = layout.checkpoint_root(models_dir)
    if aero != defaults.DEFAULT_AERO:
        own = root / aero / PHYSICS_FILE
        if own.is_file():
            return own
        notices.notice(
            f"notice: no {own}; physics-dob flies the coefficients of {root / PHYSICS_FILE}",
            taken,
        )
    return root / PHYSICS_FILE


def family_scales(
    record: dict, family: str, actuator_model: bool, path, controller: str | None = None,
    aero: str = defaults.DEFAULT_AERO,
) -> tuple | None:  # fmt: skip
    """``(q_scale (10,), r_scale (4,))`` on the paper's weights that ``family`` was tuned
    to with the actuator model ``actuator_model`` in a ``weights.json`` record, or ``None``
    where it has none (the paper's weights fly). A ``controller`` with weights of its own
    there (``"controllers"``) flies those instead of its family's, and a law's own for it
    (``"laws"``: where no weights searched on the basic plant held on that law) before
    both."""
    setting = "on" if actuator_model else "off"
    law = record.get("laws", {}).get(aero, {}).get(controller, {}).get(setting, {}).get("params")
    own = law or record.get("controllers", {}).get(controller, {}).get(setting, {}).get("params")
    entry = own or record.get("families", {}).get(family, {}).get(setting, {}).get("params")
    if not entry:
        return None
    q, r = entry.get("q_scale"), entry.get("r_scale")
    if q is None or r is None or len(q) != 10 or len(r) != 4 or min(q + r) <= 0:
        raise ValueError(
            f"{path}: the {controller if own else family} weights need 10 positive q_scale "
            f"and 4 positive r_scale values, got {q!r}, {r!r}"
        )
    return tuple(q), tuple(r)


def best_actuator(record: dict, controller: str, aero: str = defaults.DEFAULT_AERO) -> bool:
    """Whether ``controller`` flew the training cells of the plant's law ``aero`` better with
    the actuator model than without, by a ``weights.json`` record's ``actuator_model`` table
    (the basic plant's where ``aero`` has none); ``False`` where it has no entry."""
    tables = record.get("actuator_model", {})
    table = tables.get(aero) or tables.get(defaults.DEFAULT_AERO, {})
    return table.get(controller, {}).get("best") == "on"
