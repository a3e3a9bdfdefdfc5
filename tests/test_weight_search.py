"""The global search of the MPC weights (``learn.weight_search``): its grid, its scores and
its choice, on flights whose numbers are known."""

import types

import numpy as np
import pytest

from piwan_jax.control import mpc as mpc_lib
from piwan_jax.learn import tuning, weight_search


def _flights(rmse, max_error, inputs, finite=True):
    n = len(rmse)
    states = np.zeros((n, 4, 10)) if finite else np.full((n, 4, 10), np.nan)
    return types.SimpleNamespace(
        rmse=np.asarray(rmse), max_error=np.asarray(max_error), inputs=np.asarray(inputs),
        states=states, fallbacks=np.zeros(n, int),
    )  # fmt: skip


BOUNDS = mpc_lib.Bounds.box(thrust_max=40.0, rate_max=6.0)
CALM = np.tile([9.81, 0.0, 0.0, 0.0], (2, 4, 1))  # (B, N, 4): hover, far from every bound


def test_the_grid_scales_r_and_q_s_position_and_velocity_entries():
    grid = weight_search.Grid((1.0, 0.01), (2.0,), (0.5, 1.0))
    cands = grid.candidates()
    assert len(cands) == 4
    q, r = cands[1]
    assert r == (1.0,) * 4
    assert q[:3] == (2.0,) * 3 and q[3:7] == (1.0,) * 4 and q[7:] == (1.0,) * 3
    assert cands[2][1] == (0.01,) * 4  # R's scale varies slowest
    w = mpc_lib.Weights.scaled(np.asarray(q), np.asarray(r))
    np.testing.assert_allclose(np.asarray(w.q)[:3], 2.0 * np.asarray(mpc_lib.Weights.paper().q)[:3])
    with pytest.raises(ValueError, match="r_scales must be positive"):
        weight_search.Grid((0.0,))
    # the gradient tuning can start at a searched point as small as R / 100
    params = tuning.with_weights(tuning.hand_set(_estimator()), q, (0.01,) * 4)
    np.testing.assert_allclose(tuning.describe(params)["r_scale"], [0.01] * 4, rtol=1e-5)


def _estimator():
    from piwan_jax.estimators import disturbance

    return disturbance.make("dob")


def test_scores_say_how_far_off_how_often_on_a_bound_and_whether_it_held():
    calm = weight_search.score(_flights([0.1, 0.3], [0.5, 0.9], CALM), BOUNDS)
    assert calm["rmse"] == pytest.approx(0.2) and calm["max_error"] == pytest.approx(0.9)
    assert calm["saturated_fraction"] == 0.0 and calm["holds"] and not calm["diverged"]
    riding = CALM.copy()
    riding[0, :, 1] = 6.0  # one episode's roll rate on its bound every step: half the steps
    rode = weight_search.score(_flights([0.1, 0.1], [0.2, 0.2], riding), BOUNDS)
    assert rode["saturated_fraction"] == pytest.approx(0.5) and not rode["holds"]
    far = weight_search.score(_flights([0.1, 0.1], [0.2, 2.5], CALM), BOUNDS)
    assert far["diverged"] and not far["holds"]
    lost = weight_search.score(_flights([np.nan, 0.1], [np.nan, 0.2], CALM, False), BOUNDS)
    assert lost["diverged"] and lost["rmse"] == float("inf")


def test_the_choice_is_the_lowest_rmse_that_holds():
    rows = [
        {"rmse": 0.01, "holds": False},  # wins by riding the bounds: not chosen
        {"rmse": 0.03, "holds": True},
        {"rmse": 0.02, "holds": True},
    ]
    assert weight_search.choose(rows) is rows[2]
    with pytest.raises(ValueError, match="no candidate of the grid holds"):
        weight_search.choose(rows[:1])
    flown = []

    def fly(weights):
        flown.append(float(np.asarray(weights.r)[0]))
        return _flights([0.1, 0.2], [0.3, 0.4], CALM)

    out = weight_search.search(fly, weight_search.Grid((1.0, 0.1), (1.0,), (1.0,)), BOUNDS)
    paper_r = float(np.asarray(mpc_lib.Weights.paper().r)[0])
    np.testing.assert_allclose(flown, [paper_r, 0.1 * paper_r], rtol=1e-6)
    assert [row["r_scale"][0] for row in out] == [1.0, 0.1] and out[0]["holds"]


def test_a_family_keeps_the_tuned_point_only_where_it_holds_and_flies_no_worse():
    choice = {"rmse": 0.010, "holds": True}
    better, worse = {"rmse": 0.009, "holds": True}, {"rmse": 0.011, "holds": True}
    riding = {"rmse": 0.005, "holds": False}
    assert weight_search.kept({"choice": choice, "tuned": better}) is better
    assert weight_search.kept({"choice": choice, "tuned": worse}) is choice
    assert weight_search.kept({"choice": choice, "tuned": riding}) is choice
    assert weight_search.kept({"choice": choice}) is choice
    assert weight_search.kept({"choice": None}) is None


def test_the_robust_choice_is_the_best_trained_candidate_no_worse_off_the_training_cells():
    """Candidates are read in the order of their training RMSE; one that loses a robustness
    group against today's weights (or diverges there) is passed over as soon as it loses
    it, and the reading stops at the first that flies every group no worse; ``kept`` then
    flies it."""
    today = {
        "offset": {"rmse": 0.10, "diverged": False},
        "onboard": {"rmse": 0.05, "diverged": False},
    }

    def row(r, rmse, holds=True):
        return {"q_scale": [1.0] * 10, "r_scale": [r] * 4, "rmse": rmse, "holds": holds}

    # by training RMSE: 0.001 (rides its bounds: never read), 0.01 (loses the offset start),
    # 0.02 (holds everywhere, no worse), 0.03 (would hold too, but is never read)
    rows = [row(0.03, 0.04), row(0.001, 0.005, holds=False), row(0.1, 0.03), row(0.01, 0.02)]
    groups = {
        0.01: {
            "offset": {"rmse": 0.9, "diverged": False},
            "onboard": {"rmse": 0.01, "diverged": False},
        },
        0.1: {
            "offset": {"rmse": 0.08, "diverged": False},
            "onboard": {"rmse": 0.05, "diverged": False},
        },
        0.03: {
            "offset": {"rmse": 0.05, "diverged": False},
            "onboard": {"rmse": 0.04, "diverged": False},
        },
    }
    read = []
    paper_r = float(np.asarray(mpc_lib.Weights.paper().r)[0])

    def fly_group(weights, group):
        scale = round(float(np.asarray(weights.r)[0]) / paper_r, 6)
        read.append((scale, group))
        return groups[scale][group]

    pick, checked = weight_search.robust_choice(rows, fly_group, today)
    # the 0.01 candidate lost the offset start: its onboard group was never flown
    assert read == [(0.01, "offset"), (0.1, "offset"), (0.1, "onboard")]
    assert pick["r_scale"][0] == 0.1 and [c["robust_holds"] for c in checked] == [False, True]
    assert list(checked[0]["robust"]) == ["offset"]
    assert weight_search.kept({"choice": rows[3], "robust": {"choice": pick}}) is pick
    # a group that diverges fails however low its RMSE; none of the top read: None
    groups[0.1]["onboard"] = {"rmse": 0.001, "diverged": True}
    pick, checked = weight_search.robust_choice(rows, fly_group, today, top=2)
    assert pick is None and len(checked) == 2
    assert weight_search.kept({"choice": rows[3], "robust": {"choice": None}}) is None


def test_the_extension_walks_past_the_grid_s_edge_to_an_interior_minimum():
    # a bowl in log scale with its floor at R x 1/1000, position x 16, velocity x 1: beyond
    # the grid's corner; the extension must go there and stop once every neighbour is flown
    paper = mpc_lib.Weights.paper()
    floor = np.log([1e-3, 16.0, 1.0])

    def fly(weights):
        r = float(np.asarray(weights.r)[0] / np.asarray(paper.r)[0])
        q = np.asarray(weights.q) / np.asarray(paper.q)
        here = np.log([r, q[0], q[7]])
        cost = 0.01 + 0.001 * float(np.sum((here - floor) ** 2))
        return _flights([cost, cost], [0.1, 0.1], CALM)

    grid = weight_search.Grid((1.0, 0.1, 0.01), (1.0, 2.0, 4.0), (0.5, 1.0, 2.0))
    rows = weight_search.search(fly, grid, BOUNDS)
    assert weight_search.point(weight_search.choose(rows)) == (0.01, 4.0, 1.0)  # on the edge
    assert not weight_search.settled(rows)
    grown, rounds = weight_search.extend(fly, rows, BOUNDS, rounds=10)
    best = weight_search.point(weight_search.choose(grown))
    np.testing.assert_allclose(best, [0.01 / 9, 16.0, 1.0], rtol=1e-6)  # R by steps of 3
    assert weight_search.settled(grown) and rounds < 10
    assert grown[: len(rows)] == rows  # the grid's rows kept, in order
    # nothing flown twice: every pair of points differs by more than SAME on some axis
    pts = np.log([weight_search.point(r) for r in grown])
    far = np.abs(pts[:, None] - pts[None]) > np.log1p(weight_search.SAME)
    assert np.all(np.any(far, axis=-1) | np.eye(len(pts), dtype=bool))
    # out of rounds: it says so by returning the rounds it ran
    _, ran = weight_search.extend(fly, rows, BOUNDS, rounds=1)
    assert ran == 1
