"""Run by test_sharding.py in a subprocess with 4 forced host devices: a sweep and a few
training steps on all devices and on one, printed as JSON for the parent to compare."""

import json

import jax
import numpy as np

import piwan_jax as pw
from piwan_jax.base import io, sharding
from piwan_jax.learn import collect, train


def tiny_training():
    """A small dataset and a few training steps' configuration (shared with
    ``_two_process_run.py``)."""
    cfg = collect.CollectConfig(
        wind_x=(0.0, 4.0), wind_y=(0.0,), trajectories=("circle", "lemniscate"),
        seconds=1.0, backend="jax", chunk=4,
    )  # fmt: skip
    tcfg = train.TrainConfig(
        variant="tcn", epochs=1, steps_per_epoch=5, batch_size=32, window=8, channels=8,
        val_windows=64,
    )  # fmt: skip
    return collect.collect(cfg, progress=False), tcfg


def main():
    io.enable_compilation_cache()  # the suite's cache, shared with this process
    devices = jax.devices()
    names = ["circle", "lemniscate", "spiral", "ellipse", "lemniscate_t", "circle"]
    winds = [pw.wind.constant(float(i), 1.0 - i / 3) for i in range(len(names))]
    plant = pw.plant.make("jax")
    sweeps, placed = {}, {}
    for label, devs in (("all", devices), ("one", devices[:1])):
        result = pw.closed_loop.track_many(
            "nom", names, winds, plant=plant, seconds=0.6, devices=devs
        )
        sweeps[label] = np.asarray(result.positions).tolist()
        placed[f"sweep_{label}"] = len(result.positions.sharding.device_set)
    dataset, tcfg = tiny_training()
    params = {}
    for label, devs in (("all", devices), ("one", devices[:1])):
        state, _, _ = train.fit(tcfg, dataset, seeds=(0,), progress=False, devices=devs)
        params[label] = [np.asarray(a).tolist() for a in jax.tree.leaves(state.params)]
        placed[f"train_{label}"] = len(jax.tree.leaves(state.params)[0].sharding.device_set)
    mesh = sharding.batch_mesh(devices)
    out = {
        "devices": len(devices),
        "padded_6": sharding.padded(6, mesh),
        "sweep_shape": list(np.asarray(sweeps["all"]).shape),
        "sweeps": sweeps,
        "params": params,
        "placed_on_devices": placed,
    }
    print(json.dumps(out))


if __name__ == "__main__":
    main()
