"""Sweeps and training on several devices give the single-device results."""

import json
import os
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from piwan_jax.base import sharding


@pytest.mark.slow
def test_four_forced_host_devices_match_one_device():
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=4")
    env["JAX_PLATFORMS"] = "cpu"
    script = Path(__file__).with_name("_sharded_run.py")
    proc = subprocess.run(
        [sys.executable, str(script)], env=env, capture_output=True, text=True, timeout=600
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    assert out["devices"] == 4 and out["padded_6"] == 8  # padded, then cut back to 6
    assert out["sweep_shape"] == [6, 30, 3]
    # The work really ran split over the 4 devices (and on one when asked).
    placed = out["placed_on_devices"]
    assert placed["sweep_all"] == 4 and placed["sweep_one"] == 1, placed
    assert placed["train_all"] == 4 and placed["train_one"] == 1, placed
    np.testing.assert_allclose(out["sweeps"]["all"], out["sweeps"]["one"], rtol=1e-5, atol=1e-5)
    for a, b in zip(out["params"]["all"], out["params"]["one"], strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-5)


def test_one_device_mesh_changes_nothing():
    one = sharding.batch_mesh(jax.devices()[:1])
    assert one.size == 1 and sharding.padded(5, one) == 5
    x = jnp.arange(6.0)
    assert sharding.shard_leading(x, one) is x and sharding.constrain_leading(x, None) is x
