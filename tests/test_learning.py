"""Data collection, models, physics-informed training, checkpoints and Table I."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import fresh_model

from piwan_jax.evaluation import prediction
from piwan_jax.learn import collect, train
from piwan_jax.learn import dataset as data_lib
from piwan_jax.model import checkpoint, nominal
from piwan_jax.model import networks as models

SMALL = dict(
    epochs=3,
    steps_per_epoch=40,
    batch_size=64,
    pi_pool=128,
    pi_batch=32,
    pi_every=10,
    window=12,
    channels=16,
    val_windows=512,
)


@pytest.fixture(scope="module")
def dataset():
    cfg = collect.CollectConfig(
        wind_x=(0.0, 4.0),
        wind_y=(-2.0, 2.0),
        trajectories=("circle", "lemniscate"),
        seconds=3.0,
        backend="jax",
        chunk=8,
    )
    return collect.collect(cfg, progress=False)


def test_collected_labels_are_the_plant_and_nominal_is_eq1(dataset):
    assert dataset.states.shape == (8, 150, 10)
    assert dataset.inputs.shape == (8, 150, 4) and dataset.accel.shape == (8, 150, 3)
    x, u = dataset.states[3, 70], dataset.inputs[3, 70]
    np.testing.assert_allclose(dataset.nominal[3, 70], nominal.accel(x, u), rtol=1e-5)
    # The label is the plant's mean acceleration over the step: it matches the velocities.
    dv = (dataset.states[:, 1:, 7:] - dataset.states[:, :-1, 7:]) / 0.02
    np.testing.assert_allclose(dataset.accel[:, :-1], dv, atol=2e-3)
    # In wind the nominal model is wrong by about the drag (1-3 m/s^2 at 5 m/s).
    err = np.linalg.norm(np.asarray(dataset.accel - dataset.nominal), axis=-1)
    windy = np.asarray(dataset.episode_wind)[:, 0] > 3
    assert err[windy].mean() > 1.5 * err[~windy].mean()


def test_dataset_files_roundtrip_atomically_and_detect_corruption(dataset, tmp_path):
    path = data_lib.save(dataset, tmp_path / "d.npz")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["d.json", "d.npz"]  # no temp files
    back = data_lib.load(path)
    assert data_lib.digest(back) == data_lib.digest(dataset) and back.names == dataset.names
    meta = json.loads((tmp_path / "d.json").read_text())
    assert meta["config"]["wind_x"] == [0.0, 4.0] and meta["plant"]["mass"] == 0.98
    blob = bytearray(path.read_bytes())
    blob[len(blob) // 2] ^= 0xFF
    path.write_bytes(bytes(blob))
    with pytest.raises(ValueError, match="corrupt"):
        data_lib.load(path)
    with pytest.raises(ValueError, match="no dataset"):
        data_lib.load(tmp_path / "missing.npz")


def test_split_is_by_episode(dataset):
    tr, va = data_lib.split(dataset, 0.25, seed=0)
    assert tr.num_episodes == 6 and va.num_episodes == 2

    def keys(d):
        return {
            (n, tuple(np.asarray(w).tolist())) for n, w in zip(d.names, d.episode_wind, strict=True)
        }

    assert not keys(tr) & keys(va)
    assert keys(tr) | keys(va) == keys(dataset)


def test_causal_conv_never_sees_the_future_and_has_its_receptive_field():
    conv = models.CausalConv(features=4, kernel=3, dilation=2)
    x = jax.random.normal(jax.random.PRNGKey(0), (10, 3))
    params = conv.init(jax.random.PRNGKey(1), x)
    y = conv.apply(params, x)
    y2 = conv.apply(params, x.at[6:].add(5.0))
    np.testing.assert_allclose(y[:6], y2[:6], rtol=1e-6)  # the future never leaks back
    assert not np.allclose(y[6:], y2[6:])
    y3 = conv.apply(params, x.at[5].add(5.0))  # x[5] reaches y[5], y[7], y[9] only
    changed = ~np.all(np.isclose(y, y3), axis=1)
    assert changed.tolist() == [False] * 5 + [True, False, True, False, True]


def test_tcn_and_mlp_shapes_and_inputs():
    for kind in ("tcn", "mlp"):
        spec = models.ModelSpec(kind=kind, window=12, channels=8)
        params = models.init(spec, jax.random.PRNGKey(0))
        window = jax.random.normal(jax.random.PRNGKey(1), (12, models.FEATURES))
        out = models.predict(spec, params, models.Normalizer.identity(), window)
        assert out.shape == (3,)
        older = models.predict(spec, params, models.Normalizer.identity(), window.at[0].add(3.0))
        # The MLP reads only the current row; the TCN reads the history.
        assert np.allclose(out, older) == (kind == "mlp")
    with pytest.raises(ValueError, match="kind"):
        models.ModelSpec(kind="lstm")


@pytest.mark.parametrize("window,dilations", [(20, (1, 2, 4, 8)), (13, (1, 3)), (7, (2, 3, 5))])
def test_pruned_tcn_equals_the_full_sequence_one(window, dilations):
    """The TCN computes only the positions its last output depends on: outputs and
    gradients equal the textbook form's (every position of every layer), for dilations
    that divide each other (strided slices) and ones that do not (gathers)."""
    net = models.TCN(channels=8, dilations=dilations, head=(16,))
    full = net.clone(pruned=False)
    x = jax.random.normal(jax.random.PRNGKey(0), (5, window, models.FEATURES))
    params = net.init(jax.random.PRNGKey(1), x[0])
    assert jax.tree.structure(params) == jax.tree.structure(full.init(jax.random.PRNGKey(1), x[0]))

    # jitted: eager, each layer's operations would compile one by one (hundreds of programs)
    def outputs(p, m):
        return jax.vmap(lambda w: m.apply(p, w))(x)

    apply = jax.jit(outputs, static_argnums=1)
    np.testing.assert_allclose(apply(params, net), apply(params, full), rtol=1e-5, atol=1e-6)
    grad = jax.jit(jax.grad(lambda p, m: jnp.sum(outputs(p, m) ** 2)), static_argnums=1)
    g, g_full = grad(params, net), grad(params, full)
    for a, b in zip(jax.tree.leaves(g), jax.tree.leaves(g_full), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-5)
    rows = sum(len(mid) + len(want) for _, mid, want in net.plan(window))
    assert rows < 2 * window * len(dilations)  # it does prune
    if window == 20:
        assert rows == 57  # of 160


def test_pi_samples_follow_the_nominal_model():
    cfg = train.TrainConfig(**SMALL)
    pool = train.draw_pi_samples(jax.random.PRNGKey(3), 64, cfg)
    assert pool.windows.shape == (64, 12, 11) and pool.targets.shape == (64, 3)
    w = np.asarray(pool.windows)
    # Consecutive rows are one RK4 step of the nominal model apart (position is not a feature).
    x = jnp.concatenate([jnp.zeros(3), w[5, 4, :7]])
    x_next = nominal.step(x, w[5, 4, 7:], 0.02)
    np.testing.assert_allclose(x_next[3:], w[5, 5, :7], atol=1e-5)
    last = jnp.concatenate([jnp.zeros(3), w[9, -1, :7]])
    np.testing.assert_allclose(pool.targets[9], nominal.accel(last, w[9, -1, 7:]), rtol=1e-5)
    assert np.all(np.abs(np.linalg.norm(w[..., :4], axis=-1) - 1) < 1e-5)
    assert np.linalg.norm(w[:, 0, 4:7], axis=-1).max() <= cfg.pi_speed + 1e-4


def test_pi_loss_vanishes_for_the_nominal_model_and_the_field_covers_the_window():
    cfg = train.TrainConfig(**SMALL)
    pool = train.draw_pi_samples(jax.random.PRNGKey(4), 64, cfg)
    norm = models.Normalizer(
        x_mean=jnp.zeros(11),
        x_std=jnp.ones(11),
        y_mean=jnp.array([0.1, -0.2, 9.0]),
        y_std=jnp.array([1.5, 2.0, 0.5]),
    )
    nominal_out = (pool.targets - norm.y_mean[None]) / norm.y_std[None]
    assert float(train.pi_loss(nominal_out, pool.targets, norm)) < 1e-10
    assert float(train.pi_loss(nominal_out + 0.1, pool.targets, norm)) > 1e-3
    assert train.TrainConfig().spec.receptive_field >= train.TrainConfig().window


@pytest.mark.parametrize("variant, draws", [("pi-wan", 4), ("pi-tcn", 1)])
def test_pi_pool_is_redrawn_on_device_only_for_pi_wan(dataset, variant, draws):
    cfg = train.TrainConfig(variant=variant, **{**SMALL, "steps_per_epoch": 20, "pi_every": 5})
    d = train.prepare(cfg, dataset)
    init, epoch, _ = train.make_train(cfg)
    state = jax.jit(init)(jax.random.PRNGKey(0), d)
    jaxpr = str(jax.make_jaxpr(epoch)(state, d))
    assert "callback" not in jaxpr  # no host round trip inside the step
    after, _ = jax.jit(epoch)(state, d)
    assert int(after.pool_draws) == draws  # redrawn at steps 5, 10 and 15
    same = np.array_equal(np.asarray(after.pool.targets), np.asarray(state.pool.targets))
    assert same == (draws == 1)


@pytest.mark.slow  # training to convergence: the slow tier
def test_training_beats_the_nominal_model_on_validation_episodes(dataset):
    cfg = train.TrainConfig(variant="pi-wan", **{**SMALL, "epochs": 4, "steps_per_epoch": 60})
    state, history, norm = train.fit(cfg, dataset, seeds=(0,), progress=False)
    _, val = data_lib.split(dataset, cfg.val_fraction, cfg.split_seed)
    wins, labels, nom, _ = data_lib.all_windows(val, cfg.window)
    params = jax.tree.map(lambda a: a[0], state.best_params)
    pred = jax.vmap(lambda w: models.predict(cfg.spec, params, norm, w))(wins)
    rmse = float(jnp.sqrt(jnp.mean(jnp.sum((pred - labels) ** 2, -1))))
    rmse_nom = float(jnp.sqrt(jnp.mean(jnp.sum((nom - labels) ** 2, -1))))
    assert rmse < 0.7 * rmse_nom
    assert history[-1]["eval/val_rmse"][0] < history[0]["eval/val_rmse"][0]
    assert rmse == pytest.approx(float(state.best_val[0]), rel=1e-4)


@pytest.mark.slow  # three trainings compared (27 s cold); slow tier: the 6 minutes
def test_seeds_in_parallel_equal_separate_runs(dataset):
    cfg = train.TrainConfig(variant="tcn", **{**SMALL, "epochs": 1})
    both, _, _ = train.fit(cfg, dataset, seeds=(0, 1), progress=False)
    one, _, _ = train.fit(cfg, dataset, seeds=(1,), progress=False)
    for a, b in zip(jax.tree.leaves(both.params), jax.tree.leaves(one.params), strict=True):
        np.testing.assert_allclose(a[1], b[0], rtol=1e-4, atol=1e-6)


def test_non_finite_batches_are_skipped_and_counted(dataset):
    bad = dataset.replace(accel=dataset.accel.at[:, 40:60].set(jnp.nan))
    cfg = train.TrainConfig(variant="tcn", **{**SMALL, "epochs": 1, "max_skipped": 1000})
    state, history, _ = train.fit(cfg, bad, seeds=(0,), progress=False)
    assert history[-1]["train/skipped"][0] > 0
    assert all(np.all(np.isfinite(np.asarray(p))) for p in jax.tree.leaves(state.params))
    strict = train.TrainConfig(variant="tcn", **{**SMALL, "epochs": 1, "max_skipped": 0})
    with pytest.raises(FloatingPointError, match="non-finite"):
        train.fit(strict, bad, seeds=(0,), progress=False)


def test_interrupted_training_resumes_bit_identically(dataset, tmp_path):
    cfg = train.TrainConfig(variant="pi-wan", **{**SMALL, "epochs": 3, "steps_per_epoch": 15})
    full, _, _ = train.fit(cfg, dataset, seeds=(0,), progress=False)

    def stop_after_two(row):
        if row["epoch"] == 3:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        train.fit(cfg, dataset, seeds=(0,), workdir=tmp_path, progress=False, log=stop_after_two)
    resumed, history, _ = train.fit(cfg, dataset, seeds=(0,), workdir=tmp_path, progress=False)
    assert [row["epoch"] for row in history] == [1, 2, 3]
    for a, b in zip(jax.tree.leaves(full.params), jax.tree.leaves(resumed.params), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_model_checkpoint_roundtrip_and_bad_directories(dataset, tmp_path):
    cfg = train.TrainConfig(variant="tcn", **{**SMALL, "epochs": 1, "steps_per_epoch": 5})
    wins, labels, _, _ = data_lib.all_windows(dataset.select([0]), cfg.window)
    best, norm = fresh_model(cfg, seeds=2, windows=wins, labels=labels)
    path = train.save_model(tmp_path / "tcn", cfg, best, norm, {"seeds": 2})
    model = checkpoint.load_model(path)
    assert model.seeds == 2 and model.spec == cfg.spec
    params = jax.tree.map(lambda a: a[1], best)
    expect = jax.vmap(lambda w: models.predict(cfg.spec, params, norm, w))(wins[:5])
    np.testing.assert_allclose(model.predict(wins[:5], seed=1), expect, rtol=1e-6)
    assert not list(tmp_path.glob(".tcn.*"))  # the atomic write left nothing behind
    with pytest.raises(ValueError, match="no model directory"):
        checkpoint.load_model(tmp_path / "nothing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(ValueError, match="not a piwan_jax model"):
        checkpoint.load_model(tmp_path / "empty")
    (path / "model.json").write_text("{not json")
    with pytest.raises(ValueError, match="corrupt"):
        checkpoint.load_model(path)


def test_table_one_layout(dataset, tmp_path):
    cfg = train.TrainConfig(variant="tcn", **{**SMALL, "epochs": 1, "steps_per_epoch": 5})
    wins, labels, _, _ = data_lib.all_windows(dataset, cfg.window)
    params, norm = fresh_model(cfg, seeds=2, windows=wins, labels=labels)
    train.save_model(tmp_path / "tcn", cfg, params, norm, {"seeds": 2})
    test = dataset.replace(episode_wind=dataset.episode_wind.at[:].set(jnp.array([5.0, 0.0, 0.0])))
    table = prediction.prediction_table(test, {"tcn": checkpoint.load_model(tmp_path / "tcn")}, 12)
    assert table["table"] == "prediction_rmse" and table["unit"] == "m/s^2"
    assert table["wind"] == [5.0, 0.0, 0.0] and table["seeds"] == 2
    assert set(table["rows"]) == {"nom", "tcn"}
    assert set(table["rows"]["tcn"]) == {"circle", "lemniscate"}
    cell = table["rows"]["tcn"]["circle"]
    assert cell["mean"] > 0 and cell["std"] >= 0
    assert "| nom |" in prediction.markdown(table)
    with pytest.raises(ValueError, match="variant"):
        train.TrainConfig(variant="lstm")


@pytest.mark.slow  # a training graph of its own (23 s cold); slow tier: the 6 minutes
def test_pi_samples_are_spaced_at_the_datasets_control_period():
    """A 100 Hz dataset (``control_dt = 0.01``) trains with PI samples rolled out at 0.01 s:
    inside each sample, consecutive velocities differ by 0.01 s times the acceleration."""
    import jax.numpy as jnp

    e, n = 3, 40
    rng = np.random.default_rng(0)
    states = np.zeros((e, n, 10), np.float32)
    states[..., 3] = 1.0
    states[..., 7:] = rng.normal(0, 1, (e, n, 3))
    inputs = np.tile(np.array([9.81, 0.0, 0.0, 0.0], np.float32), (e, n, 1))
    accel = rng.normal(0, 0.5, (e, n, 3)).astype(np.float32)
    ds = data_lib.Dataset(
        states=jnp.asarray(states),
        inputs=jnp.asarray(inputs),
        accel=jnp.asarray(accel),
        nominal=jnp.zeros((e, n, 3)),
        wind=jnp.zeros((e, n, 3)),
        episode_wind=jnp.zeros((e, 3)),
        names=("a", "b", "c"),
        control_dt=0.01,
    )
    cfg = train.TrainConfig(
        variant="pi-wan", epochs=1, steps_per_epoch=2, batch_size=16, window=4, channels=4,
        pi_pool=32, pi_batch=8, val_windows=16,
    )  # fmt: skip
    state, _, _ = train.fit(cfg, ds, seeds=(0,), progress=False)
    wins = np.asarray(state.pool.windows[0])  # (P, T, 11): [q, v, u]
    dv = np.linalg.norm(np.diff(wins[:, :, 4:7], axis=1), axis=-1)  # (P, T - 1)
    q, v_u = jnp.asarray(wins[:, :-1, :4]), jnp.asarray(wins[:, :-1, 7:])
    x = jnp.concatenate([jnp.zeros(q.shape[:-1] + (3,)), q, jnp.asarray(wins[:, :-1, 4:7])], -1)
    acc = np.linalg.norm(np.asarray(jax.vmap(jax.vmap(nominal.accel))(x, v_u)), axis=-1)
    ratio = np.median(dv / acc)
    assert ratio == pytest.approx(0.01, rel=0.15), ratio
