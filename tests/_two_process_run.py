"""Run by test_hosts.py, once alone and once as each of two processes joined on localhost:
a sharded sweep, a few training steps, a collective checkpoint and a file every process
asks to write, printed as JSON for the parent to compare."""

import argparse
import json
from pathlib import Path

import jax
import numpy as np
from _sharded_run import tiny_training

import piwan_jax as pw
from piwan_jax.base import hosts, io
from piwan_jax.learn import train
from piwan_jax.model import checkpoint


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--coordinator")
    parser.add_argument("--processes", type=int, default=1)
    parser.add_argument("--process-id", type=int, default=0)
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args()
    hosts.join(args.coordinator, args.processes, args.process_id, timeout_s=60)
    io.enable_compilation_cache()  # the suite's cache, shared with this process
    # Alone: one device. Joined: every process's device (one each).
    devices = jax.devices() if hosts.count() > 1 else jax.local_devices()[:1]
    names = ["circle", "lemniscate", "spiral", "ellipse", "circle"]  # padded to 6 on two
    winds = [pw.wind.constant(float(i), 1.0 - i / 3) for i in range(len(names))]
    sweep = pw.closed_loop.track_many(
        "nom", names, winds, plant=pw.plant.make("jax"), seconds=0.5, devices=devices
    )
    dataset, tcfg = tiny_training()  # the 4-device test's
    work = args.out / "work"  # the resumable state: saved collectively after the epoch
    state, history, norm = train.fit(
        tcfg, dataset, seeds=(0,), progress=True, devices=devices, workdir=work
    )
    resumed, _, _ = train.fit(tcfg, dataset, seeds=(0,), progress=False, devices=devices,
                              workdir=work)  # fmt: skip
    train_devices = len(jax.tree.leaves(state.params)[0].sharding.device_set)
    params = hosts.gather(state.params)
    train.save_model(args.out / "model", tcfg, params, norm, {"seeds": 1})
    restored = checkpoint.load_model(args.out / "model")
    io.write_text(args.out / "written.json", json.dumps({"by_process": hosts.index()}))
    leaves = jax.tree.leaves(params)
    out = {
        "process": hosts.index(),
        "processes": hosts.count(),
        "devices": len(devices),
        "train_devices": train_devices,
        "sweep": np.asarray(sweep.positions).tolist(),
        "params": [np.asarray(a).tolist() for a in leaves],
        "restored": [np.asarray(a).tolist() for a in jax.tree.leaves(restored.params)],
        "resumed": [np.asarray(a).tolist() for a in jax.tree.leaves(hosts.gather(resumed.params))],
        "val_rmse": history[-1]["eval/val_rmse"],
    }
    print(json.dumps(out))


if __name__ == "__main__":
    main()
