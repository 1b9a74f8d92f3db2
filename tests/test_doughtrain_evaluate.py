"""doughtrain.evaluate and doughtrain.metrics: the evaluation table and its pieces."""

import itertools
import json

import numpy as np
import pytest

from doughtrain import metrics as M
from doughtrain.checkpoint import load_checkpoint, load_model, save_checkpoint
from doughtrain.data import load_dataset
from doughtrain.displacement import DisplacementConfig
from doughtrain.errors import RunError
from doughtrain.evaluate import evaluate, format_table, rollout
from doughtrain.synthetic import write_synthetic
from doughtrain.train import fit_displacement, train_config


def test_chamfer_emd_and_local_chamfer_against_brute_force():
    rng = np.random.default_rng(0)
    a, b = rng.normal(size=(7, 3)), rng.normal(size=(7, 3))
    d = ((a[:, None] - b[None]) ** 2).sum(-1)
    assert M.chamfer(a, b) == pytest.approx(d.min(1).mean() + d.min(0).mean(), rel=1e-12)
    best = min(np.mean([d[i, p[i]] for i in range(7)]) for p in itertools.permutations(range(7)))
    assert M.emd(a, b) == pytest.approx(best, rel=1e-12)
    assert M.emd(a, b) >= M.chamfer(a, b) / 2
    everywhere = np.ones(7, bool)
    assert M.local_chamfer(a, b, everywhere, everywhere) == pytest.approx(M.chamfer(a, b))
    near = np.arange(7) < 3
    assert M.local_chamfer(a, b, near, ~everywhere) == pytest.approx(d.min(1)[:3].mean())
    assert np.isnan(M.emd(a, b[:5]))


def test_paired_bootstrap_resamples_whole_episodes():
    lo, hi = M.paired_bootstrap(np.full(12, -0.5), np.repeat(np.arange(4), 3))
    assert lo == hi == pytest.approx(-0.5)
    rng = np.random.default_rng(1)
    diff = rng.normal(-1.0, 1.0, 60)
    lo, hi = M.paired_bootstrap(diff, np.repeat(np.arange(20), 3))
    assert lo < diff.mean() < hi < 0
    # one episode carrying all the variation: the CI of clustered data is wider than per-row resampling
    clustered = np.repeat(rng.normal(0, 1, 6), 10)
    wide = M.paired_bootstrap(clustered, np.repeat(np.arange(6), 10))
    narrow = M.paired_bootstrap(clustered, np.arange(60))
    assert wide[1] - wide[0] > 1.5 * (narrow[1] - narrow[0])


def _cube_mesh(lo=0.0, hi=1.0):
    v = np.array(list(itertools.product([lo, hi], repeat=3)), float)
    from scipy.spatial import ConvexHull
    return v, _outward(v, ConvexHull(v).simplices)


def _outward(v, faces):
    c = v.mean(0)
    f = faces.copy()
    n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    flip = (n * (v[f[:, 0]] - c)).sum(-1) < 0
    f[flip] = f[flip][:, ::-1]
    return f


def test_alpha_shape_volume_and_iou_of_a_cube():
    rng = np.random.default_rng(2)
    pts = rng.uniform(0, 1, (3000, 3))
    shape = M.AlphaShape(pts, alpha=0.3)
    assert 0.85 < shape.volume < 1.0
    v, f = _cube_mesh()
    q = rng.uniform(-0.2, 1.2, (5000, 3))
    inside = M.mesh_contains(v, f, q)
    assert np.array_equal(inside, (q >= 0).all(1) & (q <= 1).all(1))
    assert M.iou(shape, inside, q) > 0.85
    assert M.iou(M.AlphaShape(pts * 0.5, alpha=0.3), inside, q) < 0.2


@pytest.fixture(scope="module")
def published(tmp_path_factory):
    return write_synthetic(tmp_path_factory.mktemp("pub"), episodes=6, states_per_episode=3, n_points=64,
                           n_dense=400, test_episodes=2, seed=5)


@pytest.fixture(scope="module")
def run(published, tmp_path_factory):
    cfg = train_config("displacement", steps=6, eval_every=3, batch_size=4, device="cpu", emd_points=32,
                       val_fraction=0.3)
    return fit_displacement(published, tmp_path_factory.mktemp("runs") / "disp",
                            DisplacementConfig(hidden=16, active_radius_m=0.2), cfg, progress=False)


def _write_ground_truth(folder, ds):
    """The simulator's ground-truth layout for the synthetic dataset: per state the convex
    hull of its dense cloud as the 'true' mesh and volume."""
    from scipy.spatial import ConvexHull
    folder.mkdir(parents=True, exist_ok=True)
    for name, a, b in ds.episode_ranges():
        arrays, vols = {}, []
        for i in range(a, b):
            dense = ds.dense(i).astype(np.float64)
            hull = ConvexHull(dense)
            k = int(ds.state_index[i])
            arrays[f"mesh_vertices_{k}"] = dense.astype(np.float32)
            arrays[f"mesh_faces_{k}"] = _outward(dense, hull.simplices)
            vols.append(hull.volume)
        np.savez(folder / f"{name}.npz", volume=np.array(vols), **arrays)
    return folder


def test_evaluation_table_rows_columns_and_saved_predictions(published, run, tmp_path, capsys):
    ds = load_dataset(published)
    gt = _write_ground_truth(tmp_path / "ground_truth", ds)
    res = evaluate([run], save_predictions=tmp_path / "pred.npz", ground_truth=gt, progress=False)
    rows = {r["label"]: r for r in res["table"]}
    assert list(rows)[:4] == ["no change", "push prior", "splice oracle (10 mm)", "resampling floor"]
    nc, model = rows["no change"], next(r for r in res["table"] if r["kind"] == "model")
    assert nc["ratio_to_no_change"] == 1.0 and nc["gap_closed"] == 0.0 and nc["improved"] == 0.0
    assert model["selected_on"] == "val" and model["n"] == len(ds.transitions("test"))
    for key in ("cd", "cd_mm2", "cd_rms_mm", "gap_closed", "improved", "diff_ci_mm2", "emd_mm2", "local_cd_mm2",
                "volume_error", "iou"):
        assert model[key] is not None, key
    assert rows["resampling floor"]["cd"] > 0
    measured = res["ground_truth"]["measured_P_t+1"]
    assert 0 < nc["iou"] < measured["iou"] <= 1          # the measured P_t+1 is closer to the truth than P_t
    assert abs(measured["volume_error"]) < 0.3
    per = res["per_transition"]
    assert nc["cd_mm2"] == pytest.approx(np.mean(per["no change"]["cd"]) * 1e6)
    # the saved predictions
    z = np.load(tmp_path / "pred.npz")
    assert np.array_equal(z["rows"], ds.transitions("test")) and np.array_equal(z["next_rows"], z["rows"] + 1)
    assert z["predicted"].dtype == np.float32 and z["predicted"].shape == (len(z["rows"]), ds.n_points, 3)
    tm = load_model(run)
    assert np.allclose(z["predicted"], tm.predict(ds.volumetric[z["rows"]], ds.action[z["rows"]]), atol=1e-6)
    assert json.loads((run / "metrics.json").read_text())["transitions"] == len(z["rows"])
    text = format_table(res)
    assert "push prior" in text and "IoU" in text


def test_loud_warnings_for_a_per_sample_split_and_a_test_selected_checkpoint(tmp_path, capsys):
    pub = write_synthetic(tmp_path / "pub", episodes=4, states_per_episode=4, n_points=32, n_dense=200,
                          test_episodes=1, sample_split=True)
    cfg = train_config("displacement", steps=2, eval_every=1, batch_size=2, device="cpu", emd_points=16)
    r = fit_displacement(pub, tmp_path / "run", DisplacementConfig(hidden=8), cfg, progress=False)
    res = evaluate([r], progress=False, with_emd=False, floor_states=2)
    err = capsys.readouterr().err
    assert "PER-SAMPLE split" in err and any("PER-SAMPLE" in w for w in res["warnings"])
    ck = load_checkpoint(r, "best")
    del ck["selected_on"]                               # as written by an older doughtrain (best on test)
    save_checkpoint(r / "checkpoints" / "best.pt", {k: v for k, v in ck.items() if k not in ("format", "version", "path")})
    res = evaluate([r], progress=False, with_emd=False, floor_states=2)
    assert any("selected on the TEST loss" in w for w in res["warnings"])
    assert not any("TEST" in w for w in evaluate([r], which="last", progress=False, with_emd=False,
                                                  floor_states=2)["warnings"])


def test_rollout_compares_with_no_change_and_the_push_prior(published, run):
    res = rollout([run], horizon=2, progress=False)
    assert res["horizon"] == 2 and res["split"] == "test"
    per = res["per_step"]
    assert set(per) == {"no_change", "push_prior", next(k for k in per if k.startswith("displacement"))}
    assert [s["n"] for s in per["no_change"]] == res["windows"]["per_step"]
    assert res["windows"]["per_step"][0] == len(load_dataset(published).transitions("test"))
    assert (run / "plots" / "rollout_cd.png").is_file()


def test_rollout_on_the_validation_episodes(published, run):
    """--split val rolls out over the episodes the run held out to select its checkpoint
    (it once found no windows there and printed an empty table)."""
    from doughtrain.data import row_splits
    res = rollout([run], horizon=2, split="val", progress=False, out=run / "rollout-val.json")
    ds = load_dataset(published)
    val_rows = np.flatnonzero(ds.has_action & (row_splits(ds, 0.3, 0) == "val"))
    assert res["split"] == "val" and len(val_rows) and res["windows"]["per_step"][0] == len(val_rows)
    names = {w["episode"] for w in res["windows"]["list"]}
    assert names == set(ds.episode_name[ds.episode_of_state[val_rows]])
    with pytest.raises(RunError, match="unknown split"):
        rollout([run], split="valid", progress=False)


def test_zero_step_model_scores_exactly_no_change(published, tmp_path):
    """An untrained displacement model (zero last layer) is no change in the table too."""
    cfg = train_config("displacement", steps=1, eval_every=1, batch_size=2, device="cpu", lr=0.0, emd_points=16)
    r = fit_displacement(published, tmp_path / "zero", DisplacementConfig(hidden=8), cfg, progress=False)
    res = evaluate([r], progress=False, with_emd=False, floor_states=2)
    model = next(x for x in res["table"] if x["kind"] == "model")
    nc = res["table"][0]
    assert model["cd_mm2"] == nc["cd_mm2"] and model["improved"] == 0.0
    assert res["per_transition"][model["label"]]["cd"] == res["per_transition"]["no change"]["cd"]


def test_ball_shape_of_a_sampled_cube():
    """An evenly spread sample (as FPS gives) of the unit cube stands for the cube."""
    rng = np.random.default_rng(3)
    lattice = (np.stack(np.meshgrid(*[np.arange(16)] * 3, indexing="ij"), -1).reshape(-1, 3) + 0.5) / 16
    pts = lattice + rng.uniform(-0.1, 0.1, lattice.shape) / 16
    spacing = M.median_spacing(pts[None])
    grid = M.Grid(np.full(3, -0.2), np.full(3, 1.2), 0.015)
    occ = M.ball_shape(pts, spacing, grid)
    v, f = _cube_mesh()
    cube = M.mesh_contains(v, f, grid.centres()).reshape(grid.shape)
    assert M.voxel_iou(occ, cube) > 0.85
    assert 0.8 < occ.sum() * 0.015 ** 3 < 1.2
    half = M.ball_shape(pts * 0.5, 0.5 * spacing, grid)
    assert M.voxel_iou(half, cube) < 0.2
