"""doughtrain.gripper: the published finger geometry, the swept volume and the push prior."""

import math

import numpy as np
import pytest
import torch

from doughtrain import format as fmt
from doughtrain.data import make_transforms, transform_action
from doughtrain.errors import DatasetError
from doughtrain.gripper import (Gripper, finger_lines, finger_particles, finger_signed_distance, push_prior,
                                push_prior_tcp, swept_distance, tcp_frame, to_tcp, vectors_to_base)
from doughtrain.synthetic import GRIPPER

G = Gripper(0.009, -0.045, 0.010)


def _actions(n, seed=0):
    rng = np.random.default_rng(seed)
    R = np.linalg.qr(rng.normal(size=(n, 3, 3)))[0]
    R[:, :, 2] = np.cross(R[:, :, 0], R[:, :, 1])
    a = np.zeros((n, 11))
    a[:, 0:3] = rng.normal(size=(n, 3)) * 0.05
    a[:, 3:6], a[:, 6:9] = R[:, :, 0], R[:, :, 1]
    a[:, 9], a[:, 10] = rng.uniform(0.05, 0.08, n), rng.uniform(0.01, 0.03, n)
    return torch.from_numpy(a)


def test_reads_the_published_attribute_and_names_what_is_wrong():
    assert Gripper.from_attrs({"gripper": GRIPPER}, "x") == G
    with pytest.raises(DatasetError, match=r"/data/set.*'gripper' is missing"):
        Gripper.from_attrs({}, "/data/set")
    bad = {**GRIPPER, "closing_axis": "x"}
    with pytest.raises(DatasetError, match="gripper.closing_axis"):
        Gripper.from_attrs({"gripper": bad}, "x")
    with pytest.raises(DatasetError, match="lacks finger_radius"):
        Gripper.from_attrs({"gripper": {k: v for k, v in GRIPPER.items() if k != "finger_radius"}}, "x")
    with pytest.raises(DatasetError, match="top < tip"):
        Gripper.from_attrs({"gripper": {**GRIPPER, "finger_z_range": [0.01, -0.045]}}, "x")
    assert set(GRIPPER) == set(fmt.GRIPPER_KEYS)


def _in_swept_reference(q, w_open, w_min, r=0.009, top=-0.045, tip=0.010):
    """The simulator's finger_region (doughrig.grasps), restated."""
    lo, hi = sorted((w_open / 2 + r, w_min / 2 + r))
    inside = np.zeros(len(q), bool)
    for along in (q[:, 1], -q[:, 1]):
        dy = np.clip(along, lo, hi) - along
        inside |= q[:, 0] ** 2 + dy ** 2 < r ** 2
    return inside & (q[:, 2] <= tip) & (q[:, 2] >= top)


def test_swept_distance_is_zero_exactly_inside_and_matches_a_dense_sampling():
    rng = np.random.default_rng(1)
    q = rng.uniform([-0.03, -0.06, -0.07], [0.03, 0.06, 0.04], (4000, 3))
    w_open, w_min = torch.tensor([0.06]), torch.tensor([0.02])
    d = swept_distance(torch.from_numpy(q)[None], w_open, w_min, G)[0].numpy()
    inside = _in_swept_reference(q, 0.06, 0.02)
    assert np.array_equal(d <= 0, inside | (d <= 0) & ~inside & (d == 0))
    assert (d[inside] == 0).all() and (d[~inside] > 0).mean() > 0.99
    # brute force: distance to a dense sampling of the swept prism
    s = rng.uniform([-0.009, -0.05, -0.045], [0.009, 0.05, 0.010], (400000, 3))
    s = s[_in_swept_reference(s, 0.06, 0.02)]
    from scipy.spatial import cKDTree
    brute = cKDTree(s).query(q[~inside])[0]
    assert np.abs(brute - d[~inside]).max() < 1.5e-3 and np.median(brute - d[~inside]) > -1e-4


def test_fingertips_sit_ten_mm_beyond_the_tcp_along_the_approach_axis():
    a = _actions(1)
    R, t = tcp_frame(a)
    lines = finger_lines(a[0].numpy(), G, n=5)          # (4n, 3): width before (two fingers), closed (two)
    tip = lines[4]                                        # last point of the first finger
    want = t[0].numpy() + 0.010 * R[0, :, 2].numpy() - a[0, 9].item() / 2 * R[0, :, 1].numpy()
    assert np.allclose(tip, want, atol=1e-12)
    top = lines[0]
    assert np.allclose(top, t[0].numpy() - 0.045 * R[0, :, 2].numpy() - a[0, 9].item() / 2 * R[0, :, 1].numpy())


def test_finger_particles_lie_on_the_finger_surfaces():
    a = _actions(3, seed=2)
    f = finger_particles(a.float(), G, fractions=(0.0, 1.0))
    R, t = tcp_frame(a.float())
    q = to_tcp(f, R, t)
    for b in range(3):
        for frac, w in ((0, a[b, 9]), (1, a[b, 10])):
            part = q[b, frac * 96:(frac + 1) * 96]
            axis = float(w) / 2 + G.finger_radius
            radial = torch.sqrt(part[:, 0] ** 2 + (part[:, 1].abs() - axis) ** 2)
            assert torch.allclose(radial, torch.full_like(radial, G.finger_radius), atol=1e-5)
    d = finger_signed_distance(q[:, 96:].double(), a[:, 10], G)
    assert d.abs().max() < 1e-5


def test_push_prior_clears_the_swept_volume_and_leaves_the_rest():
    rng = np.random.default_rng(3)
    q = torch.from_numpy(rng.uniform([-0.02, -0.05, -0.06], [0.02, 0.05, 0.02], (1, 5000, 3)))
    w_open, w_min = torch.tensor([0.06], dtype=torch.float64), torch.tensor([0.02], dtype=torch.float64)
    moved = push_prior_tcp(q, w_open, w_min, G)
    inside = swept_distance(q, w_open, w_min, G) <= 0
    assert inside.sum() > 100
    assert torch.equal(moved[~inside], q[~inside])
    # moved points sit on the closed fingers' inner faces: on the surface, and between the fingers
    d = finger_signed_distance(moved[inside][None], w_min, G)
    assert d.abs().max() < 1e-9
    assert (moved[inside][:, 1].abs() <= 0.02 / 2 + G.finger_radius).all()
    assert torch.equal(moved[..., [0, 2]], q[..., [0, 2]])


def test_push_prior_is_equivariant_under_the_augmentation_and_the_finger_swap():
    a = _actions(4, seed=4).float()
    R, t = tcp_frame(a)
    q = torch.randn(4, 300, 3) * 0.02
    p = vectors_to_base(q, R) + t[:, None]                # points around each TCP, base frame
    base = push_prior(p, a, G)
    T, m = make_transforms(torch.tensor([0.3, 1.1, 2.0, 4.0]), torch.tensor([False, True, False, True]))
    moved = push_prior(p @ T.transpose(1, 2), transform_action(a, T, m), G)
    assert torch.allclose(moved, base @ T.transpose(1, 2), atol=1e-6)
    swapped = a.clone()
    swapped[:, 3:9] = -swapped[:, 3:9]                    # R diag(-1, -1, 1): the same gripper, fingers swapped
    assert torch.allclose(push_prior(p, swapped, G), base, atol=1e-6)
    assert not torch.equal(base, p)


def test_transform_action_moves_the_fingers_with_the_cloud():
    a = _actions(6, seed=5)
    T, m = make_transforms(torch.arange(6) * (2 * math.pi / 60) * 7, torch.arange(6) % 2 == 1)
    moved = transform_action(a, T.double(), m)
    for i in range(6):
        got = finger_lines(moved[i].numpy(), G)
        want = finger_lines(a[i].numpy(), G) @ T[i].double().numpy().T
        d = np.sqrt(((got[:, None] - want[None]) ** 2).sum(-1))
        assert d.min(1).max() < 1e-6 and d.min(0).max() < 1e-6
