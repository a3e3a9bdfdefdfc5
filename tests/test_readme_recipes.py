"""The README's command blocks run as printed: the own-data recipe scores the models it just
trained and writes nothing into the shipped ``checkpoints/``; the short commands on shipped
data run too. Each line runs in-process through ``piwan_jax.cli.main``, with only size flags
appended (``SIZE``)."""

import json
import re
import shlex
from pathlib import Path

import jax
import numpy as np
import pytest

from piwan_jax import cli
from piwan_jax.base import io
from piwan_jax.control import layout
from piwan_jax.learn import collect
from piwan_jax.logs import rows as flight_log
from piwan_jax.model import trajectories

ROOT = Path(__file__).resolve().parents[1]

# What a short run appends, by the command's first words: sizes only, never a path or a
# setting that changes what is scored.
SIZE = {
    ("identify",): "--iterations 5".split(),
    ("train", "pi-wan"): "--seeds 0,1 --epochs 1 --steps-per-epoch 10 --batch-size 32".split(),
    ("train", "pi-wan-physics"): "--epochs 1 --steps-per-epoch 10 --batch-size 64".split(),
    ("track",): "--seconds 1".split(),
    ("fly",): "--seconds 1".split(),
}


def readme_commands(text: str) -> list[list[str]]:
    """Every ``piwan ...`` line of the README's bash blocks, continuation lines joined and
    comments dropped, as argument lists without the leading ``piwan``."""
    out = []
    for block in re.findall(r"```bash\n(.*?)```", text, flags=re.S):
        joined = re.sub(r"\\\n\s*", " ", block)
        for line in joined.splitlines():
            words = shlex.split(line, comments=True)
            if words[:1] == ["piwan"]:
                out.append(words[1:])
    return out


def _size(argv: list[str]) -> list[str]:
    variant = argv[argv.index("--variant") + 1] if "--variant" in argv else None
    extra = SIZE.get((argv[0], variant)) or SIZE.get((argv[0],), [])
    return [*argv, *extra]


def _write_logs(tmp: Path) -> None:
    """Two CSV logs as `piwan import` reads them, flown on the twin in steady wind with the
    position set-point: four flights to learn from, two others to score on."""
    cfg = collect.CollectConfig(
        wind_x=(2.0, 5.0), wind_y=(0.0,), trajectories=("circle", "lemniscate", "ellipse"),
        seconds=10.0, backend="jax", chunk=6,
    )  # fmt: skip
    flown = collect.collect(cfg, progress=False)
    n = flown.steps
    times = flown.control_dt * np.arange(n)
    setpoints = np.stack([
        np.asarray(jax.vmap(trajectories.get(name).position)(times)) for name in flown.names
    ])  # fmt: skip
    for path, episodes in (("my_flights.csv", [0, 1, 2, 3]), ("my_test_flights.csv", [4, 5])):
        e = len(episodes)
        flight_log.write_csv(
            tmp / path,
            np.concatenate([times + 20.0 * i for i in range(e)]),
            np.asarray(flown.states)[episodes].reshape(-1, 10),
            np.asarray(flown.inputs)[episodes].reshape(-1, 4),
            accel=np.asarray(flown.accel)[episodes].reshape(-1, 3),
            setpoint=setpoints[episodes].reshape(-1, 3),
            episode=np.repeat(np.arange(e), n),
        )


def _own_data_block(text: str) -> list[list[str]]:
    mine = ("data/mine", "runs/mine")
    return [argv for argv in readme_commands(text) if any(a.startswith(mine) for a in argv)]


@pytest.mark.slow  # training, identification and MJX flights: the slow tier
def test_the_own_data_recipe_scores_the_models_it_trained(
    tmp_path, monkeypatch, capsys, mjx_plant
):  # mjx_plant: `track` flies MJX, whose internals promote ranks
    monkeypatch.chdir(tmp_path)
    monkeypatch.delenv("PIWAN_CHECKPOINTS", raising=False)
    shipped = layout.shipped_root()
    before = io.digest(shipped)
    _write_logs(tmp_path)
    block = _own_data_block((ROOT / "README.md").read_text())
    names = [argv[0] for argv in block]
    for word in ("import", "identify", "train", "evaluate", "track"):
        assert word in names, f"the README's own-data block lacks `piwan {word}`"
    tables = []
    for argv in block:
        capsys.readouterr()
        assert cli.main(_size(argv)) == 0, argv
        out = capsys.readouterr().out
        if argv[:2] == ["evaluate", "--prediction"]:
            tables.append(json.loads(out))
    assert len(tables) == 2  # per flight, and along the horizon
    mine = tmp_path / "runs" / "mine"
    for table in tables:
        models = table["models"]
        assert table["models_dir"] == "runs/mine"
        assert models["pi-wan"]["model"] == str(Path("runs/mine/pi-wan"))
        assert models["pi-wan"]["model_sha256"] == io.digest(mine / "pi-wan")
        assert models["pi-wan-physics"]["model"] == str(Path("runs/mine/pi-wan-physics"))
        assert models["pi-wan-physics"]["model_sha256"] == io.digest(mine / "pi-wan-physics")
        assert models["physics-dob"]["coefficients"] == str(Path("runs/mine/physics-dob.json"))
        assert models["physics-dob"]["coefficients_sha256"] == io.digest(mine / "physics-dob.json")
        assert models["nom"] == {}
        # the scored flights are the test log's, the rows every estimator of the command
        assert set(table["rows_by_flight"]["pi-wan"]) == {"my_test_flights:0", "my_test_flights:1"}
        assert table["rate_loop"] == "p" and table["aero"] == "basic"  # a log's own plant
    assert "horizon" in tables[1]
    assert io.digest(shipped) == before, "the recipe wrote into the shipped checkpoints/"


@pytest.mark.slow  # MJX flights and a log's import: the slow tier
def test_the_readmes_short_commands_on_shipped_data_run(tmp_path, monkeypatch, capsys, mjx_plant):
    monkeypatch.chdir(tmp_path)
    monkeypatch.delenv("PIWAN_CHECKPOINTS", raising=False)
    shipped = layout.shipped_root()
    before = io.digest(shipped)
    short = []
    for argv in readme_commands((ROOT / "README.md").read_text()):
        if any(a.startswith(("runs/", "data/mine", "my_")) for a in argv):
            continue  # the pipeline's and the own-data recipe's, which need their training
        if (
            argv[0] in ("track", "fly")
            or argv[:2] == ["evaluate", "--flight"]
            or (argv[0] == "import" and argv[1].startswith("tests/data/"))
        ):
            short.append([str(ROOT / a) if a.startswith("tests/data/") else a for a in argv])
    assert {a[0] for a in short} >= {"track", "fly", "import", "evaluate"}
    for argv in short:
        assert cli.main(_size(argv)) == 0, argv
        capsys.readouterr()
    assert (tmp_path / "data" / "px4.npz").is_file()
    assert io.digest(shipped) == before
