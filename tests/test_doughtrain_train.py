"""doughtrain.train: learning happens, runs are deterministic and resumable, strategies behave."""

import numpy as np
import pytest
import torch

from doughtrain.checkpoint import load_checkpoint, load_model, read_json
from doughtrain.data import TrainingData, fit_normaliser, load_dataset
from doughtrain.errors import RunError
from doughtrain.models import (AutoEncoder, AutoEncoderConfig, DynamicsConfig, DynamicsModelConfig, MLPDecoderConfig,
                               PointNet2Config, PointNetConfig, PointTransformerConfig, SetAbstraction)
from doughtrain.synthetic import write_synthetic
from doughtrain.train import AutoEncoderObjective, TrainConfig, fit_autoencoder, fit_dynamics

N = 64


def _ae_cfg(latent=32):
    return AutoEncoderConfig("pointnet", "mlp", PointNetConfig(latent, (32, 64)), MLPDecoderConfig(latent, N, (64,)))


def _cfg(**kw):
    base = dict(steps=6, batch_size=8, lr=1e-3, eval_every=3, device="cpu", threads=1)
    return TrainConfig(**{**base, **kw})


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return write_synthetic(tmp_path_factory.mktemp("pub"), episodes=5, states_per_episode=4, n_points=N,
                           n_dense=300, test_episodes=1)


@pytest.fixture(scope="module")
def ae_run(dataset, tmp_path_factory):
    return fit_autoencoder(dataset, tmp_path_factory.mktemp("runs") / "ae", _ae_cfg(),
                           _cfg(steps=60, eval_every=30, lr=2e-3), progress=False)


def _early_late(run):
    y = np.array(read_json(run / "history.json")["train"])[:, 1]
    return y[:10].mean(), y[-10:].mean()


def test_autoencoder_loss_falls(ae_run):
    early, late = _early_late(ae_run)
    assert late < 0.6 * early


def test_dynamics_loss_falls(dataset, tmp_path):
    run = fit_dynamics(dataset, tmp_path / "dynA", "A", "cd", model_cfg=DynamicsModelConfig(_ae_cfg()),
                       cfg=_cfg(steps=60, eval_every=30, lr=2e-3), progress=False)
    early, late = _early_late(run)
    assert late < 0.6 * early


def test_checkpoint_reloads_and_reproduces_its_test_loss(ae_run, dataset):
    ckpt = load_checkpoint(ae_run, "last")
    a, b = load_model(ae_run, "last"), load_model(ae_run / "checkpoints" / "last.pt")
    ds = load_dataset(dataset)
    pts = ds.volumetric[:3]
    assert np.array_equal(a.reconstruct(pts), b.reconstruct(pts))
    data = TrainingData.build(ds, a.cloud, a.normaliser, torch.device("cpu"), val_fraction=ckpt["train_config"]["val_fraction"])
    data.cache_neighbourhoods(a.model.encoder)
    assert AutoEncoderObjective(a.model, data, TrainConfig(**ckpt["train_config"])).val_loss() == ckpt["val_loss"]


def test_resume_equals_uninterrupted_run(dataset, tmp_path):
    straight = fit_autoencoder(dataset, tmp_path / "straight", _ae_cfg(), _cfg(), progress=False)
    part = fit_autoencoder(dataset, tmp_path / "part", _ae_cfg(), _cfg(steps=3), progress=False)
    fit_autoencoder(dataset, part, _ae_cfg(), _cfg(), resume=True, progress=False)
    s1, s2 = load_checkpoint(straight, "last")["model"], load_checkpoint(part, "last")["model"]
    assert all(torch.equal(s1[k], s2[k]) for k in s1)
    again = fit_autoencoder(dataset, tmp_path / "again", _ae_cfg(), _cfg(), progress=False)
    assert all(torch.equal(s1[k], load_checkpoint(again, "last")["model"][k]) for k in s1)  # seeded


def test_a_checkpoint_of_an_unknown_kind_is_one_clear_error(ae_run, tmp_path):
    import shutil

    from doughtrain.checkpoint import save_checkpoint
    from doughtrain.errors import RunError
    ckpt = torch.load(ae_run / "checkpoints" / "last.pt", map_location="cpu", weights_only=True)
    run = tmp_path / "odd"
    shutil.copytree(ae_run, run)
    save_checkpoint(run / "checkpoints" / "last.pt", {**ckpt, "kind": "wavelet"})
    with pytest.raises(RunError, match="unknown model kind 'wavelet'; a checkpoint holds one of autoencoder"):
        load_model(run, "last")


def test_existing_run_needs_resume_and_same_settings(dataset, ae_run):
    with pytest.raises(RunError, match="--resume"):
        fit_autoencoder(dataset, ae_run, _ae_cfg(), _cfg(), progress=False)
    with pytest.raises(RunError, match="train.lr"):
        fit_autoencoder(dataset, ae_run, _ae_cfg(), _cfg(steps=60, lr=1e-4), resume=True, progress=False)


def test_resume_of_a_run_older_than_a_setting_takes_the_settings_base_default(dataset, ae_run, tmp_path):
    import json
    import shutil
    run = tmp_path / "old"
    shutil.copytree(ae_run, run)
    cfg_file = run / "config.json"
    stored = json.loads(cfg_file.read_text())
    del stored["train"]["repulsion_weight"]                  # as written before the setting existed
    cfg_file.write_text(json.dumps(stored))
    same = dict(steps=60, eval_every=30, lr=2e-3)              # ae_run's settings
    fit_autoencoder(dataset, run, _ae_cfg(), _cfg(**same), resume=True, progress=False)
    cfg_file.write_text(json.dumps(stored))
    with pytest.raises(RunError, match="train.repulsion_weight"):
        fit_autoencoder(dataset, run, _ae_cfg(), _cfg(**same, repulsion_weight=0.5), resume=True, progress=False)


def test_strategy_b_freezes_the_autoencoder_and_c_tunes_it(dataset, ae_run, tmp_path):
    ae = load_checkpoint(ae_run)["model"]
    for strategy, frozen in (("B", True), ("C", False)):
        run = fit_dynamics(dataset, tmp_path / strategy, strategy, "cd", autoencoder=ae_run,
                           model_cfg=DynamicsModelConfig(_ae_cfg(), DynamicsConfig()), cfg=_cfg(steps=3), progress=False)
        ck = load_checkpoint(run, "last")
        same = all(torch.equal(ck["model"][f"autoencoder.{k}"], v) for k, v in ae.items())
        assert same == frozen
        assert ck["normaliser"] == load_checkpoint(ae_run)["normaliser"]
    run = fit_dynamics(dataset, tmp_path / "latent", "B", "latent", autoencoder=ae_run, cfg=_cfg(steps=3), progress=False)
    assert load_checkpoint(run, "last")["loss"] == "latent"


@pytest.mark.parametrize("strategy,loss,ae,words", [("A", "latent", None, "needs --strategy B"),
                                                     ("C", "latent", "x", "needs --strategy B"),
                                                     ("B", "cd", None, "needs a pre-trained autoencoder")])
def test_bad_strategy_combinations(dataset, tmp_path, strategy, loss, ae, words):
    with pytest.raises(RunError, match=words):
        fit_dynamics(dataset, tmp_path / "x", strategy, loss, autoencoder=ae, cfg=_cfg(), progress=False)


@pytest.mark.parametrize("encoder", ["pointnet2", "point-transformer"])
def test_cached_neighbourhoods_match_on_the_fly(dataset, encoder):
    tiny = {"pointnet2": PointNet2Config(16, (SetAbstraction(0.5, 0.3, (8,)), SetAbstraction(0.3, 0.6, (16,))), (16,), 8),
            "point-transformer": PointTransformerConfig(16, (8, 16), (8, 8), 0.25, 6, 8)}[encoder]
    ds = load_dataset(dataset)
    model = AutoEncoder(AutoEncoderConfig(encoder, "mlp", tiny, MLPDecoderConfig(16, N, (16,))))
    data = TrainingData.build(ds, "volumetric", fit_normaliser(ds, "volumetric"), torch.device("cpu"))
    data.cache_neighbourhoods(model.encoder, chunk=3)
    rows = torch.tensor([0, 5, 11, 17])
    assert torch.equal(model.encoder(data.points[rows], data.neighbourhoods_of(rows)), model.encoder(data.points[rows]))


def test_prediction_in_metres(dataset, ae_run, tmp_path):
    run = fit_dynamics(dataset, tmp_path / "d", "B", "cd", autoencoder=ae_run, cfg=_cfg(steps=2), progress=False)
    tm = load_model(run)
    ds = load_dataset(dataset)
    i = int(ds.transitions("test")[0])
    pred = tm.predict(ds.volumetric[i], ds.action[i])
    assert pred.shape == (N, 3)
    assert np.linalg.norm(pred.mean(0) - ds.platform_centre) < 2 * tm.normaliser.scale   # metres, near the platform
    assert tm.predict(ds.volumetric[[i, i]], ds.action[[i, i]]).shape == (2, N, 3)


def test_checkpoints_are_selected_on_validation_and_never_read_the_test_split(tmp_path):
    """Poison every test state with NaN: a loop that looked at the test split would record NaN."""
    import zarr
    pub = write_synthetic(tmp_path / "pub", episodes=6, states_per_episode=3, n_points=N, n_dense=300, test_episodes=2)
    g = zarr.open_group(str(pub / "v1.zarr"), mode="r+")
    test = np.repeat(g["meta/split"][:] == "test", np.diff(np.r_[0, g["meta/episode_ends"][:]]))
    for name in ("data/volumetric", "data/shell"):
        a = g[name][:]
        a[test] = np.nan
        g[name][:] = a
    run = fit_dynamics(pub, tmp_path / "dynA", "A", "cd", model_cfg=DynamicsModelConfig(_ae_cfg()),
                       cfg=_cfg(steps=6, eval_every=3, val_fraction=0.3), progress=False)
    hist = read_json(run / "history.json")
    assert hist["val_split"] == "val" and "test" not in hist
    assert all(np.isfinite(v) for _, v, _ in hist["val"])
    best, last = load_checkpoint(run, "best"), load_checkpoint(run, "last")
    assert best["selected_on"] == "val" and best["val_loss"] == min(v for _, v, _ in hist["val"])
    assert last["step"] == 6
