"""Training throughput of the default PI-WAN step in JAX, and of PyTorch on the same job.

    python experiments/bench_train.py --json

Prints one JSON object: ``jax_samples_per_s`` (training windows per second of the jitted
PI-WAN step: data windows gathered on device, the PI pool redrawn every K steps on device,
Adam), with XLA's ``flops_per_step`` and the ``gflops_per_s`` they make; the same for the
textbook TCN whose every layer computes every position (``jax_full_sequence_*``; the
library's TCN computes only what its last output depends on); and ``torch_samples_per_s``
for a PyTorch implementation of the same network (dilated causal TCN, same widths), the same
loss ``L_SL + λ L_PI`` and the same redraw of the PI pool (nominal RK4 rollouts in torch), at
the setting that ran fastest of 1 / all threads x full-sequence ``nn.Conv1d`` / the same
pruning x fp32 / bf16 autocast (all reported in ``torch_by_setting``). The
dataset is synthetic (throughput does not depend on its values). PyTorch is optional: the
script says so when it is missing (``pip install torch==2.13.0`` takes the CPU build).
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import os
import platform
import time

import jax
import jax.numpy as jnp
import numpy as np

from piwan_jax.learn import dataset, train
from piwan_jax.model import networks as models
from piwan_jax.model import nominal


def _synthetic(episodes: int = 40, steps: int = 1000) -> dataset.Dataset:
    rng = np.random.default_rng(0)
    q = rng.normal(size=(episodes, steps, 4)) * 0.1 + np.array([1.0, 0, 0, 0])
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    states = np.concatenate(
        [rng.normal(size=(episodes, steps, 3)), q, rng.normal(size=(episodes, steps, 3))], -1
    )
    inputs = rng.normal(size=(episodes, steps, 4)) + np.array([9.81, 0, 0, 0])
    accel = rng.normal(size=(episodes, steps, 3))
    f = jnp.float32
    return dataset.Dataset(
        states=jnp.asarray(states, f),
        inputs=jnp.asarray(inputs, f),
        accel=jnp.asarray(accel, f),
        nominal=jnp.asarray(accel, f),
        wind=jnp.zeros((episodes, steps, 3), f),
        episode_wind=jnp.zeros((episodes, 3), f),
        names=("circle",) * episodes,
    )


@contextlib.contextmanager
def _full_sequence():
    """Train the textbook TCN (every layer computes every position) for comparison; the
    library's TCN computes only the positions its last output depends on."""
    original = models.ModelSpec.module

    def module(spec):
        net = original(spec)
        return net.clone(pruned=False) if isinstance(net, models.TCN) else net

    models.ModelSpec.module = module
    try:
        yield
    finally:
        models.ModelSpec.module = original


def _flops_per_step(cfg: train.TrainConfig, dataset) -> float | None:
    """XLA's count of floating-point operations in one jitted training step: an epoch of one
    step with a one-window validation (XLA counts a loop's body once, whatever its trip
    count, so the real epoch's count would not divide by its steps)."""
    cfg = dataclasses.replace(cfg, steps_per_epoch=1, val_windows=1)
    d = train.prepare(cfg, dataset)
    init, epoch, _ = train.make_train(cfg)
    state = jax.jit(init)(jax.random.PRNGKey(0), d)
    try:
        cost = jax.jit(epoch).lower(state, d).compile().cost_analysis()
        cost = cost[0] if isinstance(cost, list | tuple) else cost
        return float(cost["flops"])
    except Exception:  # cost analysis is best-effort across jax versions
        return None


def jax_rate(cfg: train.TrainConfig, dataset, epochs: int) -> tuple[float, float]:
    d = train.prepare(cfg, dataset)
    init, epoch, _ = train.make_train(cfg)
    state = jax.jit(init)(jax.random.PRNGKey(0), d)
    run = jax.jit(epoch)
    start = time.perf_counter()
    state, m = run(state, d)
    jax.block_until_ready(m)
    compile_s = time.perf_counter() - start
    start = time.perf_counter()
    for _ in range(epochs):
        state, m = run(state, d)
    jax.block_until_ready(m)
    wall = time.perf_counter() - start
    return epochs * cfg.steps_per_epoch * cfg.batch_size / wall, compile_s


def torch_rate(
    cfg: train.TrainConfig, dataset, steps: int, threads: int, pruned: bool = False,
    bf16: bool = False,
) -> float:  # fmt: skip
    """PyTorch's training windows per second: ``nn.Conv1d`` over the whole sequence, or
    (``pruned``) only the positions the last output depends on, as the library's TCN does
    (the same plan, gathered with ``index_select`` and one ``F.linear`` per convolution);
    ``bf16``: the forward pass under CPU bf16 autocast."""
    import torch
    from torch import nn

    torch.set_num_threads(threads)
    torch.manual_seed(0)
    c, k, t = cfg.channels, 3, cfg.window
    dilations = (1, 2, 4, 8)
    plan = models.TCN(c, k, dilations, pruned=pruned).plan(t)

    def gather(x, have, want):  # x (B, C, len(have)) -> (B, C, len(want)), zero before 0
        zero = torch.zeros_like(x[:, :, :1])
        index = torch.tensor([have.index(p) if p >= 0 else len(have) for p in want])
        return torch.cat([x, zero], 2).index_select(2, index)

    class Conv(nn.Conv1d):
        def run(self, x, have, want):
            d = self.dilation[0]
            # Conv1d's tap j reads x[t - (k - 1 - j) d]
            taps = [gather(x, have, [p - (k - 1 - j) * d for p in want]) for j in range(k)]
            z = torch.stack(taps, -1).permute(0, 2, 1, 3).flatten(2)  # (B, n, C k)
            return nn.functional.linear(z, self.weight.flatten(1), self.bias).transpose(1, 2)

    class Block(nn.Module):
        def __init__(self, cin, d, rows):
            super().__init__()
            self.pad, self.rows = (k - 1) * d, rows
            self.c1 = Conv(cin, c, k, dilation=d)
            self.c2 = Conv(c, c, k, dilation=d)
            self.skip = nn.Identity() if cin == c else nn.Conv1d(cin, c, 1)

        def forward(self, x):  # (B, C, T) or, pruned, (B, C, len(have))
            if not pruned:
                y = nn.functional.gelu(self.c1(nn.functional.pad(x, (self.pad, 0))))
                y = self.c2(nn.functional.pad(y, (self.pad, 0)))
                return nn.functional.gelu(y + self.skip(x))
            have, mid, want = self.rows
            y = nn.functional.gelu(self.c1.run(x, have, mid))
            y = self.c2.run(y, mid, want)
            return nn.functional.gelu(y + self.skip(gather(x, have, want)))

    class Net(nn.Module):
        def __init__(self):
            super().__init__()
            self.blocks = nn.Sequential(
                *[Block(11 if i == 0 else c, d, plan[i]) for i, d in enumerate(dilations)]
            )
            self.head = nn.Sequential(nn.Linear(c, 64), nn.GELU(), nn.Linear(64, 3))

        def forward(self, w):  # (B, T, 11)
            with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
                out = self.head(self.blocks(w.transpose(1, 2))[:, :, -1])
            return out.float()

    net = Net()
    opt = torch.optim.Adam(net.parameters(), lr=cfg.learning_rate)
    feats = torch.tensor(np.asarray(dataset.features()))
    accel = torch.tensor(np.asarray(dataset.accel))
    e, n = feats.shape[0], feats.shape[1]
    g = nominal.GRAVITY

    def xdot(x, u):
        w, qx, qy, qz = x[:, 3], x[:, 4], x[:, 5], x[:, 6]
        wx, wy, wz = u[:, 1], u[:, 2], u[:, 3]
        qd = 0.5 * torch.stack(
            [
                -qx * wx - qy * wy - qz * wz,
                w * wx + qy * wz - qz * wy,
                w * wy - qx * wz + qz * wx,
                w * wz + qx * wy - qy * wx,
            ],
            1,
        )
        bz = torch.stack(
            [2 * (qx * qz + w * qy), 2 * (qy * qz - w * qx), 1 - 2 * (qx**2 + qy**2)], 1
        )
        acc = u[:, :1] * bz - torch.tensor([0.0, 0.0, g])
        return torch.cat([x[:, 7:], qd, acc], 1)

    def draw(p):
        x = torch.zeros(p, 10)
        x[:, 3] = 1.0
        x[:, 7:] = torch.randn(p, 3) * cfg.pi_speed / 2
        us = torch.cat(
            [torch.rand(p, t, 1) * g + 0.6 * g, (torch.rand(p, t, 3) * 2 - 1) * cfg.pi_rate], -1
        )
        rows = []
        for i in range(t):
            u = us[:, i]
            rows.append(torch.cat([x[:, 3:], u], 1))
            if i < t - 1:
                h = 0.02
                k1 = xdot(x, u)
                k2 = xdot(x + h / 2 * k1, u)
                k3 = xdot(x + h / 2 * k2, u)
                k4 = xdot(x + h * k3, u)
                x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
                x = torch.cat(
                    [x[:, :3], x[:, 3:7] / x[:, 3:7].norm(dim=1, keepdim=True), x[:, 7:]], 1
                )
        return torch.stack(rows, 1), xdot(x, us[:, -1])[:, 7:]

    pool_w, pool_y = draw(cfg.pi_pool)
    offsets = torch.arange(t)

    def step(i):
        nonlocal pool_w, pool_y
        if i > 0 and i % cfg.pi_every == 0:
            with torch.no_grad():
                pool_w, pool_y = draw(cfg.pi_pool)
        ep = torch.randint(0, e, (cfg.batch_size,))
        st = torch.randint(t - 1, n, (cfg.batch_size,))
        windows = feats[ep[:, None], st[:, None] - (t - 1) + offsets[None]]
        pick = torch.randint(0, cfg.pi_pool, (cfg.pi_batch,))
        loss = ((net(windows) - accel[ep, st]) ** 2).mean()
        loss = loss + cfg.lam * ((net(pool_w[pick]) - pool_y[pick]) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()

    for i in range(10):
        step(i)
    start = time.perf_counter()
    for i in range(steps):
        step(i)
    return steps * cfg.batch_size / (time.perf_counter() - start)


def run(
    epochs: int = 3, steps_per_epoch: int = 200, torch_steps: int = 300, textbook: bool = True
) -> dict:
    cfg = train.TrainConfig(variant="pi-wan", steps_per_epoch=steps_per_epoch)
    dataset = _synthetic()
    rate, compile_s = jax_rate(cfg, dataset, epochs)
    flops = _flops_per_step(cfg, dataset)
    full_rate = full_flops = None
    if textbook:
        with _full_sequence():
            full_rate, _ = jax_rate(cfg, dataset, epochs)
            full_flops = _flops_per_step(cfg, dataset)
    steps_per_s = rate / cfg.batch_size
    result = {
        "jax_samples_per_s": round(rate),
        "compile_s": round(compile_s, 2),
        "flops_per_step": None if flops is None else round(flops),
        "gflops_per_s": None if flops is None else round(flops * steps_per_s / 1e9, 2),
        # the textbook TCN (every position of every layer), same network and loss
        "jax_full_sequence_samples_per_s": None if full_rate is None else round(full_rate),
        "full_sequence_flops_per_step": None if full_flops is None else round(full_flops),
        "torch_samples_per_s": None,
        "torch_setting": None,
        "torch_by_setting": {},
        "config": {
            k: cfg.to_dict()[k]
            for k in ("batch_size", "pi_batch", "pi_pool", "pi_every", "window", "channels", "lam")
        },
    }
    try:
        import torch

        result["torch"] = torch.__version__
        by = result["torch_by_setting"]
        for threads in sorted({1, os.cpu_count() or 1}):
            for pruned in (False, True):
                name = f"{threads} threads, {'pruned' if pruned else 'full sequence'}, fp32"
                by[name] = round(torch_rate(cfg, dataset, torch_steps, threads, pruned))
        best_threads = max(by, key=by.get).split(" ")[0]
        for pruned in (False, True):
            name = f"{best_threads} threads, {'pruned' if pruned else 'full sequence'}, bf16"
            by[name] = round(
                torch_rate(cfg, dataset, torch_steps, int(best_threads), pruned, bf16=True)
            )
        best = max(by, key=by.get)
        result["torch_setting"] = best
        result["torch_samples_per_s"] = by[best]
        result["jax_over_torch"] = round(rate / by[best], 2)
        torch_textbook = max(v for n, v in by.items() if "full sequence" in n)
        if full_rate is not None:
            ratio = round(full_rate / torch_textbook, 2)
            result["jax_full_sequence_over_torch_full_sequence"] = ratio
    except ImportError:
        result["torch_missing"] = "PyTorch not installed: pip install torch==2.13.0 (CPU build)"
    result["machine"] = {
        "cpu_count": os.cpu_count(),
        "processor": platform.processor() or platform.machine(),
        "jax": jax.__version__,
    }
    return result


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", action="store_true", help="print one JSON object (default)")
    parser.add_argument("--epochs", type=int, default=3)
    parser.add_argument("--steps-per-epoch", type=int, default=200)
    parser.add_argument("--torch-steps", type=int, default=300)
    parser.add_argument(
        "--textbook",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="also measure the textbook TCN (every position of every layer)",
    )
    args = parser.parse_args(argv)
    print(json.dumps(run(args.epochs, args.steps_per_epoch, args.torch_steps, args.textbook)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
