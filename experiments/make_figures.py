"""The paper's figures from the shipped checkpoints (what the README shows).

    python experiments/make_figures.py --out docs

Writes ``tracks.png`` (3-D tracks and projections, Nom-MPC against PI-WAN-MPC on spiral,
warped_ellipse and lemniscate_e at 5 m/s), ``prediction.png`` (predicted against true v' on
warped_ellipse) and ``prediction_rmse.png`` (Table I as bars, with ``table1.json``) via
``piwan_jax.evaluation.reproduce.figures``. The test data is read from ``--test-data`` (written by
``piwan evaluate --prediction``) or collected there when missing. Prints one JSON object.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import piwan_jax as pw
from piwan_jax.base import io
from piwan_jax.evaluation import prediction, reproduce
from piwan_jax.learn import collect, dataset, train
from piwan_jax.model import checkpoint


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="docs")
    parser.add_argument("--models", default=None, help="directory of VARIANT/ (shipped)")
    parser.add_argument("--test-data", default="data/test.npz")
    parser.add_argument(
        "--backend",
        choices=pw.base.defaults.PLANT_BACKENDS,
        default=pw.base.defaults.DEFAULT_BACKEND,
    )
    parser.add_argument("--seconds", type=float, default=20.0, help="episode length")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args(argv)
    start = time.perf_counter()
    models = pw.control.layout.checkpoint_root(args.models)
    plant = pw.plant.make(args.backend)
    test_path = Path(args.test_data)
    if test_path.is_file():
        test = dataset.load(test_path)
    else:
        test = collect.collect_test(seconds=args.seconds, plant=plant, progress=not args.json)
        dataset.save(test, test_path)
    trained = {v: checkpoint.load_model(models / v) for v in train.VARIANTS}
    window = max(m.spec.window for m in trained.values())
    out = Path(args.out)
    io.write_text(
        out / "table1.json", json.dumps(prediction.prediction_table(test, trained, window))
    )
    how = (
        f"python experiments/make_figures.py --out {args.out} --backend {args.backend} "
        f"--seconds {args.seconds:g} (models {models.name}/)"
    )
    paths = reproduce.figures(
        out,
        plant=plant,
        test=test,
        trained=trained,
        seconds=args.seconds,
        how=how,
        models_dir=models.resolve(),
    )
    result = {k: str(v) for k, v in paths.items()}
    result["wall_s"] = round(time.perf_counter() - start, 1)
    print(json.dumps(result) if args.json else f"wrote {result}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
