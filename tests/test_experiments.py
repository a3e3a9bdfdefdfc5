"""Smoke tests: every experiment script's ``main()`` runs on a tiny configuration and prints
one JSON object with the keys its issue names."""

import json

import pytest

from experiments import bench_plant


@pytest.mark.usefixtures("mjx_plant")  # MJX inside: default rank promotion
def test_bench_plant_prints_its_keys(capsys):
    assert (
        bench_plant.main(["--json", "--batches", "2", "--control-steps", "2", "--repeats", "1"])
        == 0
    )
    result = json.loads(capsys.readouterr().out)
    for key in ("mjx_steps_per_s", "twin_steps_per_s", "mujoco_c_steps_per_s"):
        assert result[key]["2"] > 0, key
    assert result["compile_s"]["mjx"]["2"] > 0
