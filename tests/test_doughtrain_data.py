"""doughtrain.data: the published-format loader, normalisation and the augmentation."""

import math
import shutil

import numpy as np
import pytest
import torch

from doughtrain.data import (COL1, COL2, Normaliser, TrainingData, fit_normaliser, gripper_points, load_dataset,
                             make_transforms, random_transforms, resolve_store, rotation_from_action, row_splits,
                             transform_action, transform_points, validation_episodes)
from doughtrain.errors import DatasetError
from doughtrain.gripper import Gripper
from doughtrain.synthetic import PLATFORM_CENTRE, squeeze, write_synthetic

LONG_FINGERS = Gripper(0.009, -0.4, 0.0)   # 0.4 long, tips at the TCP


@pytest.fixture(scope="module")
def published(tmp_path_factory):
    return write_synthetic(tmp_path_factory.mktemp("pub"), episodes=4, states_per_episode=[3, 4, 3, 2],
                           n_points=64, n_dense=300, test_episodes=1)


def test_accepts_store_name_folder_and_latest_file(published):
    store = published / "v1.zarr"
    assert resolve_store(published) == store
    assert resolve_store(published / "latest") == store
    assert resolve_store(store) == store


@pytest.mark.parametrize("case", ["missing", "not_a_store", "bad_latest"])
def test_bad_paths_give_clear_errors(tmp_path, case):
    if case == "missing":
        path, words = tmp_path / "nope", "does not exist"
    elif case == "not_a_store":
        path, words = tmp_path, "not a published dataset"
    else:
        (tmp_path / "latest").write_text("v9\n")
        path, words = tmp_path, "names version 'v9'"
    with pytest.raises(DatasetError, match=words):
        load_dataset(path)


def test_missing_array_is_named(tmp_path, published):
    copy = tmp_path / "copy"
    shutil.copytree(published, copy)
    shutil.rmtree(copy / "v1.zarr" / "data" / "action")
    with pytest.raises(DatasetError, match="data/action"):
        load_dataset(copy)


def test_transitions_stay_inside_episodes_and_splits(published):
    ds = load_dataset(published)
    ep = ds.episode_of_state
    assert ds.n_states == 12 and list(ds.episode_ends) == [3, 7, 10, 12]
    for split in ("train", "test"):
        rows = ds.transitions(split)
        assert np.all(ep[rows] == ep[rows + 1])
        assert np.all(ds.split[ep[rows]] == split)
    assert len(ds.transitions("train")) == 2 + 3 + 2 and len(ds.transitions("test")) == 1
    assert np.all(np.isnan(ds.action[~ds.has_action]))


def test_normaliser_unit_sphere_and_round_trip(published):
    ds = load_dataset(published)
    norm = fit_normaliser(ds, "volumetric")
    pts = norm.points(ds.volumetric[ds.states("train")])
    assert np.linalg.norm(pts, axis=-1).max() == pytest.approx(1.0, abs=1e-5)
    T, _ = random_transforms(len(pts), torch.Generator().manual_seed(0))
    moved = transform_points(torch.from_numpy(pts), T)
    assert moved.norm(dim=-1).max() <= 1.0 + 1e-5    # augmentation keeps the unit sphere
    assert np.allclose(norm.points_to_metres(pts), ds.volumetric[ds.states("train")], atol=1e-6)
    a = ds.action[ds.has_action]
    assert np.allclose(norm.action_to_metres(norm.action(a)), a, atol=1e-6)
    assert norm.chamfer_to_mm2(1.0) == pytest.approx((norm.scale * 1000) ** 2)


def _random_actions(n, seed=0):
    rng = np.random.default_rng(seed)
    R = np.linalg.qr(rng.normal(size=(n, 3, 3)))[0]
    R[:, :, 2] = np.cross(R[:, :, 0], R[:, :, 1])             # proper rotations
    a = np.zeros((n, 11))
    a[:, 0:3] = rng.normal(size=(n, 3)) * 0.3
    a[:, COL1], a[:, COL2] = R[:, :, 0], R[:, :, 1]
    a[:, 9], a[:, 10] = rng.uniform(0.5, 0.8, n), rng.uniform(0.1, 0.4, n)
    return a


def _same_set(p, q, tol=1e-5):
    d = np.sqrt(((p[:, None] - q[None]) ** 2).sum(-1))
    return d.min(1).max() < tol and d.min(0).max() < tol


def test_action_transform_commutes_with_gripper_geometry():
    """gripper(transform(a)) == T gripper(a): finger contact lines and the approach axis."""
    n = 24
    actions = _random_actions(n)
    T, m = make_transforms(torch.arange(n) * (2 * math.pi / 60) * 7, torch.arange(n) % 2 == 1)
    moved = transform_action(torch.from_numpy(actions).float(), T, m).double().numpy()
    Td = T.double().numpy()
    for i in range(n):
        R = rotation_from_action(moved[i])
        assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-5)
        assert np.allclose(R.T @ R, np.eye(3), atol=1e-5)
        assert np.allclose(R[:, 2], Td[i] @ rotation_from_action(actions[i])[:, 2], atol=1e-5)  # approach axis
        want = gripper_points(actions[i], LONG_FINGERS) @ Td[i].T
        assert _same_set(gripper_points(moved[i], LONG_FINGERS), want)


def test_naive_mirror_of_both_columns_breaks_the_gripper():
    """Why the fix is needed: [M c1, M c2, M c3] has det -1, and the 6D representation
    rebuilds the third column as M c1 x M c2 = -M c3, flipping the approach axis."""
    a = _random_actions(1)
    T, m = make_transforms(torch.tensor([0.0]), torch.tensor([True]))
    naive = a.copy()
    for s in (slice(0, 3), COL1, COL2):
        naive[0, s] = T[0].double().numpy() @ a[0, s]
    M = T[0].double().numpy()
    c3 = rotation_from_action(a[0])[:, 2]
    assert np.linalg.det(np.stack([naive[0, COL1], naive[0, COL2], M @ c3], -1)) == pytest.approx(-1.0)
    assert np.allclose(rotation_from_action(naive[0])[:, 2], -M @ c3)
    want = gripper_points(a[0], LONG_FINGERS) @ T[0].double().numpy().T
    assert not _same_set(gripper_points(naive[0], LONG_FINGERS), want)


def test_augmentation_commutes_with_the_squeeze(published):
    """squeeze(T P, T A) == T squeeze(P, A) for the synthetic physics: the action transform
    puts the gripper where the transformed dough expects it."""
    ds = load_dataset(published)
    norm = Normaliser(PLATFORM_CENTRE, 1.0)
    i = int(ds.transitions("train")[0])
    dense = ds.dense(i).astype(np.float64)
    a = ds.action[i].astype(np.float64)
    T, m = make_transforms(torch.tensor([6 * 13 * math.pi / 180]), torch.tensor([True]))
    Td = T[0].double().numpy()
    move = lambda p: norm.points_to_metres(norm.points(p) @ Td.T)  # noqa: E731
    a_moved = norm.action_to_metres(transform_action(torch.from_numpy(norm.action(a))[None], T.double(), m)[0].numpy())
    z0 = PLATFORM_CENTRE[2]
    assert np.allclose(squeeze(move(dense), a_moved, move(dense), z0), move(squeeze(dense, a, dense, z0)), atol=1e-9)


def test_doughtrain_never_imports_the_engine():
    """The published format is the contract: no module of doughtrain imports doughbuild, stages
    or the simulator (doughrig)."""
    import ast
    from pathlib import Path

    import doughtrain.cli
    for f in Path(doughtrain.cli.__file__).parent.glob("*.py"):
        for node in ast.walk(ast.parse(f.read_text())):
            names = ([a.name for a in node.names] if isinstance(node, ast.Import)
                     else [node.module or ""] if isinstance(node, ast.ImportFrom) and node.level == 0 else [])
            assert not any(n.split(".")[0] in ("doughbuild", "stages", "doughrig") for n in names), f"{f.name} imports {names}"


def test_per_sample_split_uses_state_split(tmp_path):
    ds = load_dataset(write_synthetic(tmp_path, episodes=3, states_per_episode=4, n_points=32, n_dense=100,
                                      test_episodes=1, sample_split=True))
    assert ds.split_mode == "sample" and set(ds.split) == {"mixed"}
    assert list(ds.state_split()) == ["train"] * 8 + ["test", "train", "test", "train"]
    assert list(ds.transitions("test")) == [8, 10] and 9 in ds.transitions("train")


def test_format_module_is_plain_constants_and_the_loader_uses_it():
    import ast
    from pathlib import Path

    from doughtrain import format as fmt
    tree = ast.parse(Path(fmt.__file__).read_text())
    assert not [n for n in ast.walk(tree) if isinstance(n, (ast.Import, ast.ImportFrom, ast.FunctionDef, ast.ClassDef))]
    assert fmt.SCHEMA_VERSION == 1 and set(fmt.REQUIRED_ARRAYS) <= set(fmt.ARRAYS)
    assert fmt.ARRAYS["data/shell"] == ("state", "point", "xyz") and "gripper" in fmt.READ_ATTRS
    assert len(fmt.ACTION_LAYOUT) == 11 and fmt.ACTION_LAYOUT[9:] == fmt.GRIPPER_FRAME["width_columns"]


def test_a_dataset_without_the_gripper_attribute_says_so_where_it_is_needed(tmp_path):
    pub = write_synthetic(tmp_path, episodes=3, states_per_episode=3, n_points=32, n_dense=100, test_episodes=1,
                          gripper=False)
    ds = load_dataset(pub)                     # the arrays still load (the thesis models do not need it)
    with pytest.raises(DatasetError, match=rf"{ds.path}.*'gripper' is missing"):
        ds.gripper


def test_published_gripper_is_checked_at_load(tmp_path):
    import zarr
    pub = write_synthetic(tmp_path, episodes=3, states_per_episode=3, n_points=32, n_dense=100, test_episodes=1)
    g = zarr.open_group(str(pub / "v1.zarr"), mode="r+")
    g.attrs["gripper"] = {**g.attrs["gripper"], "finger_shape": "box"}
    with pytest.raises(DatasetError, match="finger_shape 'box'"):
        load_dataset(pub)


def test_validation_episodes_come_from_train_by_name_and_stay_put(tmp_path):
    small = load_dataset(write_synthetic(tmp_path / "a", episodes=10, states_per_episode=3, n_points=32,
                                         n_dense=100, test_episodes=2))
    big = load_dataset(write_synthetic(tmp_path / "b", episodes=16, states_per_episode=3, n_points=32,
                                       n_dense=100, test_episodes=2))
    val = validation_episodes(small, 0.25)
    train_names = {str(n) for n, s in zip(small.episode_name, small.split) if s == "train"}
    assert val and val < train_names
    assert validation_episodes(small, 0.25) == val                       # deterministic
    assert val <= validation_episodes(big, 0.25)                         # adding episodes moves none
    rows = row_splits(small, 0.25)
    assert set(rows) == {"train", "val", "test"}
    assert (rows == "test").sum() == (small.state_split() == "test").sum()   # test rows never move
    data = TrainingData.build(small, "volumetric", fit_normaliser(small, "volumetric"), torch.device("cpu"),
                              val_fraction=0.25)
    ep = small.episode_of_state
    for split in ("train", "val", "test"):
        names = {str(small.episode_name[ep[i]]) for i in data.transitions[split].tolist()}
        assert names <= (val if split == "val" else train_names - val if split == "train"
                         else {str(n) for n, s in zip(small.episode_name, small.split) if s == "test"})
    assert validation_episodes(small, 0.0) == set()
