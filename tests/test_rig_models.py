"""Unit tests of the rig's models: shapes, grasps, the squeeze, kinematics, noise."""

import importlib
import time

import numpy as np
import pytest
from scipy import ndimage
from scipy.spatial import ConvexHull

from doughrig import deform, dough, grasps, kinematics, shapes
from doughrig.geometry import make_T, rot_z
from doughrig.noise import CameraNoise, NoiseModel, noisy_colour, noisy_depth
from doughrig.scene import FINGER_RADIUS, MAX_FINGER_WIDTH, block_mesh
from doughrig.spec import PLATFORM

GRID = dough.platform_grid()
rig_simulate = importlib.import_module("doughrig.simulate")  # the package's `simulate` is the function


@pytest.mark.parametrize("name", shapes.SHAPE_NAMES)
def test_shape_volume_fit_and_rod(name):
    occ = shapes.make_shape(name, GRID, np.random.default_rng(1))
    assert occ.sum() * GRID.voxel**3 == pytest.approx(shapes.TARGET_VOLUME, rel=0.02)
    footprint = np.argwhere(occ.any(2))
    assert footprint.min() >= shapes.EDGE_MARGIN_MM
    assert (footprint.max(0) < np.array(GRID.shape[:2]) - shapes.EDGE_MARGIN_MM).all()
    height_mm = np.argwhere(occ)[:, 2].max() + 1
    assert 20 <= height_mm <= 40
    centre = (np.array(GRID.shape[:2]) // 2)
    assert occ[centre[0], centre[1], :5].all(), "the dough sits on the mounting rod"
    mesh = dough.surface_mesh(GRID, occ)
    assert dough.mesh_volume(mesh) == pytest.approx(occ.sum() * GRID.voxel**3, rel=0.01)


def test_concave_shapes_are_concave():
    for name in shapes.SHAPE_NAMES:
        top = np.argwhere(shapes.make_shape(name, GRID, np.random.default_rng(2)).any(2))
        solidity = len(top) / ConvexHull(top).volume  # footprint area / convex hull area
        assert (solidity > 0.95) if name in ("disc", "square") else (solidity < 0.9), (name, solidity)


@pytest.fixture(scope="module")
def squeezed():
    rng = np.random.default_rng(5)
    occ = shapes.make_shape("disc", GRID, rng)
    grasp = grasps.sample_grasp(GRID, occ, rng)
    after, report = deform.squeeze(GRID, occ, grasp, rng)
    return occ, grasp, after, report


def test_squeeze_conserves_voxels(squeezed):
    before, _, after, report = squeezed
    assert report.removed > 0
    assert after.sum() == before.sum()
    assert dough.mesh_volume(dough.surface_mesh(GRID, after)) == pytest.approx(before.sum() * GRID.voxel**3, rel=0.01)


def test_no_dough_left_in_swept_fingers(squeezed):
    _, grasp, after, _ = squeezed
    q = grasp.to_tcp(GRID.points(np.argwhere(after)))
    assert not grasps.finger_region(q, grasp.width_open, grasp.width_min).any()


def test_far_dough_unchanged(squeezed):
    before, grasp, after, report = squeezed
    changed = np.argwhere(before ^ after)
    swept_mask = np.zeros(GRID.shape, bool)
    q_all = grasp.to_tcp(GRID.points(np.argwhere(np.ones(GRID.shape, bool))))
    swept_mask.ravel()[:] = grasps.finger_region(q_all, grasp.width_open, grasp.width_min)
    distance_mm = ndimage.distance_transform_edt(~swept_mask)[tuple(changed.T)] * GRID.voxel * 1000
    assert distance_mm.max() <= report.reach_mm + 1.5
    assert distance_mm.max() < deform.MARGIN * 1000


def test_squeeze_is_deterministic(squeezed):
    before, grasp, after, _ = squeezed
    again, _ = deform.squeeze(GRID, before, grasp, np.random.default_rng(5))
    other, _ = deform.squeeze(GRID, before, grasp, np.random.default_rng(5))
    assert (again == other).all()


def test_sampled_grasps_are_meaningful():
    rng = np.random.default_rng(11)
    occ = shapes.make_shape("H", GRID, rng)
    points = GRID.points(np.argwhere(occ))
    for _ in range(5):
        g = grasps.sample_grasp(GRID, occ, rng)
        R = g.T_base_tcp[:3, :3]
        assert np.degrees(np.arccos(-R[2, 2])) <= 10 + 1e-6, "TCP z points down, tilt <= 10 deg"
        assert MAX_FINGER_WIDTH >= g.width_open >= g.width_min + grasps.MIN_CLOSING
        q = g.to_tcp(points)
        assert not grasps.finger_region(q, g.width_open, g.width_open, up=0.3).any(), "open fingers straddle the dough"
        assert grasps.finger_region(q, g.width_open, g.width_min).mean() >= grasps.DISPLACED_FRACTION[0]
        assert not grasps.finger_region(g.to_tcp(grasps.rod_points()), g.width_open, g.width_min).any()
        for w in (g.width_open, g.width_min):
            assert grasps.finger_tip_lowest_z(g.T_base_tcp, w) >= PLATFORM["top_z"] + grasps.TIP_HEIGHT[0] - 1e-9


def test_finger_region_geometry():
    # Width 40 mm: the finger axes are at y = +-(20 + 9) mm; tips 10 mm beyond the TCP.
    q = np.array([[0, 0.029, 0], [0, -0.029, 0.009], [0, 0.0195, 0], [0, 0, 0], [0, 0.029, 0.012], [0.0085, 0.029, 0]])
    assert grasps.finger_region(q, 0.04, 0.04).tolist() == [True, True, False, False, False, True]
    assert FINGER_RADIUS == 0.009


def test_ik_reaches_a_tilted_grasp():
    T = make_T(grasps.tcp_rotation(0.7, np.radians([6, -5, 0])), [0.55, -0.04, 0.02]) @ np.linalg.inv(kinematics.T_HAND_TCP)
    q = kinematics.solve_ik(T, kinematics.Q_READY)
    assert np.allclose(kinematics.hand_pose(q), T, atol=1e-6)
    assert (q >= kinematics.JOINT_LOWER).all() and (q <= kinematics.JOINT_UPPER).all()


def test_ready_pose_points_the_hand_down():
    assert np.allclose(kinematics.R_HAND_READY[:, 2], [0, 0, -1], atol=1e-9)
    assert np.allclose(rot_z(0) @ kinematics.R_HAND_READY, kinematics.R_HAND_READY)


def test_block_mesh_is_closed_and_asymmetric():
    mesh = block_mesh()
    edges = np.sort(np.concatenate([mesh.faces[:, [0, 1]], mesh.faces[:, [1, 2]], mesh.faces[:, [2, 0]]]), axis=1)
    _, counts = np.unique(edges, axis=0, return_counts=True)
    assert (counts == 2).all(), "every edge shared by exactly two triangles"
    assert dough.mesh_volume(mesh) == pytest.approx(26e-6)
    assert np.allclose(mesh.vertices.min(0), [-0.025, -0.02, 0]) and np.allclose(mesh.vertices.max(0), [0.025, 0.02, 0.03])


def test_noise_is_seeded_and_realsense_like():
    model = NoiseModel()
    z = np.full((60, 80), 0.4)
    z[:, 40:] = 0.5  # a depth edge
    z[:5] = 0.0  # no hit
    cos_view = np.ones_like(z)
    cos_view[10:15] = 0.05  # grazing
    a = noisy_depth(model, "d435i", (0.19, 1.2), z, cos_view, np.random.default_rng(0))
    b = noisy_depth(model, "d435i", (0.19, 1.2), z, cos_view, np.random.default_rng(0))
    assert (a == b).all() and a.dtype == np.uint16
    assert (a[:5] == 0).all() and (a[10:15] == 0).all()
    flat = a[20:, 5:30].astype(float)
    flat = flat[flat > 0]
    assert abs(flat.mean() - 400) < 1 and 0.2 < flat.std() < 1.5  # sigma(0.4 m) = 0.57 mm, then 1 mm steps
    edge = a[20:, 39:41].astype(float)
    assert ((edge > 405) & (edge < 495)).any(), "flying pixels between the two depths"
    rgb = noisy_colour(model, CameraNoise.draw(model, np.random.default_rng(1)), np.full((8, 8, 3), 0.5), np.random.default_rng(2))
    assert rgb.dtype == np.uint8 and 100 < rgb.mean() < 155 and rgb.std() > 0.5


# Seed 84, episode s00_e001 ("C"): the squeeze of its 3rd grasp never settles.  Before the
# fix the fill looped for tens of minutes (trimming cut off the same few cheap cells every
# round) and `doughbuild simulate --seed 84` hung on it; now it fails in MAX_FILL_ROUNDS
# rounds and the grasp is redrawn from the episode's stream.
STUCK_KEY, STUCK_EPISODE = (84, 0, 1), "s00_e001"


@pytest.fixture(scope="module")
def before_stuck_grasp():
    """The episode replayed up to its 3rd grasp: the dough then, the two grasps so far
    and the generator's state just before the stuck grasp is drawn."""
    rng = np.random.default_rng([*STUCK_KEY, rig_simulate._EPISODE])
    occ = shapes.make_shape("C", GRID, rng)
    assert int(rng.integers(3, 6)) == 3
    so_far = []
    for _ in range(2):
        so_far.append(grasps.sample_grasp(GRID, occ, rng))
        occ, _ = deform.squeeze(GRID, occ, so_far[-1], rng)
    return occ, so_far, rng.bit_generator.state


def _rng_at(state):
    rng = np.random.default_rng()
    rng.bit_generator.state = state
    return rng


def test_stuck_squeeze_fails_fast(before_stuck_grasp):
    occ, _, state = before_stuck_grasp
    rng = _rng_at(state)
    grasp = grasps.sample_grasp(GRID, occ, rng)
    t = time.perf_counter()
    with pytest.raises(deform.SqueezeError, match="did not settle"):
        deform.squeeze(GRID, occ, grasp, rng)
    assert time.perf_counter() - t < 30


def test_unsqueezable_grasp_is_redrawn_deterministically(before_stuck_grasp):
    occ, _, state = before_stuck_grasp
    runs = [deform.sample_and_squeeze(GRID, occ, _rng_at(state)) for _ in range(2)]
    (g1, after1, report1, redraws1), (g2, after2, report2, redraws2) = runs
    assert redraws1 == redraws2 == 1
    assert (g1.T_base_tcp == g2.T_base_tcp).all() and (g1.width_open, g1.width_min) == (g2.width_open, g2.width_min)
    assert (after1 == after2).all() and report1 == report2
    assert after1.sum() == occ.sum() and report1.removed > 0
    # The redraw continues the same stream: first grasp (its squeeze fails), then the next draw.
    rng = _rng_at(state)
    stuck = grasps.sample_grasp(GRID, occ, rng)
    with pytest.raises(deform.SqueezeError):
        deform.squeeze(GRID, occ, stuck, rng)
    assert (grasps.sample_grasp(GRID, occ, rng).T_base_tcp == g1.T_base_tcp).all()
    assert not (stuck.T_base_tcp == g1.T_base_tcp).all()


def test_episode_with_an_unsqueezable_grasp_simulates(before_stuck_grasp):
    _, so_far, _ = before_stuck_grasp
    shape, states, episode_grasps, redraws = rig_simulate._episode_states(STUCK_EPISODE, STUCK_KEY, (3, 5))
    assert shape == "C" and len(episode_grasps) == 3 and len(states) == 4 and redraws == 1
    assert len({int(s.sum()) for s in states}) == 1, "every state keeps the voxel count"
    for a, b in zip(so_far, episode_grasps):  # the grasps before the redraw are unchanged
        assert (a.T_base_tcp == b.T_base_tcp).all()


def test_no_simulable_grasp_names_the_episode(monkeypatch):
    def never(grid, occupancy, grasp, rng):
        raise deform.SqueezeError("squeeze: no room left around the fingers for the displaced dough")

    monkeypatch.setattr(deform, "squeeze", never)
    with pytest.raises(RuntimeError, match=rf"episode s00_e004 \(seed 5\), grasp 1: no simulable grasp in "
                                           rf"{deform.MAX_REDRAWS + 1} draws.*no room left"):
        rig_simulate._episode_states("s00_e004", (5, 0, 4), (1, 1))
