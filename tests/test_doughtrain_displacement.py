"""doughtrain.displacement: no change at initialisation, symmetry by construction, and learning."""

import math

import pytest
import torch

from doughtrain.checkpoint import load_model
from doughtrain.data import load_dataset, make_transforms, transform_action, transform_points
from doughtrain.displacement import DisplacementConfig, DisplacementModel, _pools
from doughtrain.gripper import tcp_frame, vectors_to_base
from doughtrain.synthetic import write_synthetic
from doughtrain.train import fit_displacement, train_config

GRIPPER_N = {"finger_radius": 0.009, "z_top": -0.045, "z_tip": 0.010}
BACKBONES = ("mlp", "graph")


def _model(backbone, zero=True, seed=0, **kw):
    torch.manual_seed(seed)
    cfg = DisplacementConfig(backbone=backbone, hidden=16, knn=6, finger_knn=4, scale=0.05, gripper_m=GRIPPER_N,
                             active_radius_m=0.03, **kw)
    m = DisplacementModel(cfg).double()
    if not zero:
        with torch.no_grad():
            for p in m.head[-1].parameters():
                p.normal_(0, 0.1)
    return m.eval()


def _scene(B=3, N=200, seed=0):
    """Clouds in normalised units (scale 0.05 m) around grasps with tilted TCPs."""
    g = torch.Generator().manual_seed(seed)
    pts = torch.rand(B, N, 3, generator=g, dtype=torch.float64) * torch.tensor([1.2, 1.2, 0.6]) - torch.tensor([0.6, 0.6, 0.0])
    a = torch.zeros(B, 11, dtype=torch.float64)
    for b in range(B):
        yaw, tilt = float(torch.rand(1, generator=g)) * 6.28, 0.15 * float(torch.rand(1, generator=g))
        c, s = math.cos(yaw), math.sin(yaw)
        x = torch.tensor([c, s, 0.0], dtype=torch.float64)
        y = torch.tensor([-s * math.cos(tilt), c * math.cos(tilt), math.sin(tilt)], dtype=torch.float64)
        a[b, 3:6], a[b, 6:9] = x, y
        a[b, 0:3] = torch.tensor([0.1 * b - 0.1, 0.05, 0.25], dtype=torch.float64)
        a[b, 9], a[b, 10] = 1.0, 0.3
    return pts, a


@pytest.mark.parametrize("backbone", BACKBONES)
def test_zero_initialised_model_is_no_change_bit_for_bit(backbone):
    pts, a = _scene()
    for action_input in (True, False):
        m = _model(backbone, action_input=action_input)
        assert torch.equal(m(pts, a), pts)
        m.float()
        assert torch.equal(m(pts.float(), a.float()), pts.float())


@pytest.mark.parametrize("backbone", BACKBONES)
def test_rotation_about_vertical_axis_and_mirror_move_the_prediction(backbone):
    m = _model(backbone, zero=False)
    pts, a = _scene(seed=1)
    base = m(pts, a)
    assert (base - pts).abs().max() > 1e-3                # a real, non-zero displacement
    T, mir = make_transforms(torch.tensor([0.7, 2.9, 5.1]), torch.tensor([False, True, True]))
    T = T.double()
    moved = m(transform_points(pts, T), transform_action(a, T, mir))
    assert torch.allclose(moved, transform_points(base, T), atol=1e-9)


@pytest.mark.parametrize("backbone", BACKBONES)
def test_horizontal_shift_and_finger_swap(backbone):
    m = _model(backbone, zero=False, seed=3)
    pts, a = _scene(seed=2)
    base = m(pts, a)
    shift = torch.tensor([0.13, -0.21, 0.0], dtype=torch.float64)
    a2 = a.clone()
    a2[:, 0:3] += shift
    assert torch.allclose(m(pts + shift, a2), base + shift, atol=1e-9)
    swapped = a.clone()
    swapped[:, 3:9] = -swapped[:, 3:9]                    # R diag(-1,-1,1): the same gripper
    assert torch.allclose(m(pts, swapped), base, atol=1e-9)


def test_without_symmetrisation_the_finger_swap_is_not_free():
    """The averaging over sign flips is what makes the swap exact (the test above can fail)."""
    m = _model("mlp", zero=False, seed=3, symmetrise=False)
    with torch.no_grad():
        for layer in m.encoder:
            if isinstance(layer, torch.nn.Linear):
                layer.weight.normal_(0, 1.0)
    pts, a = _scene(seed=2)
    swapped = a.clone()
    swapped[:, 3:9] = -swapped[:, 3:9]
    assert not torch.allclose(m(pts, swapped), m(pts, a), atol=1e-6)


def test_side_pools_equal_three_separate_masked_maxes_values_and_gradients():
    """The pool over every point is built from the two sides' (and the points at y == 0):
    the same values and gradients as masking three times, with empty pools at 0."""
    g = torch.Generator().manual_seed(0)
    e = torch.randn(5, 40, 6, generator=g, requires_grad=True)
    mask = torch.rand(5, 40, generator=g) < 0.5
    mask[0] = False                                     # no point at all
    mask[1] = False
    mask[1, 3] = True                                   # one point, on the axis
    y = torch.randn(5, 40, generator=g)
    y[1, 3] = 0.0
    y[2, :10] = 0.0
    y[3] = y[3].abs()                                   # no point at y < 0

    def one(m):
        return e.masked_fill(~m[..., None], float("-inf")).max(1).values.nan_to_num(0.0, neginf=0.0)
    want = torch.cat([one(mask), one(mask & (y > 0)), one(mask & (y < 0))], -1)
    got = _pools(e, mask, y)
    weights = torch.randn(want.shape, generator=g)
    assert torch.equal(got, want) and torch.equal(got[0], torch.zeros(18))
    assert torch.equal(torch.autograd.grad((got * weights).sum(), e)[0],
                       torch.autograd.grad((want * weights).sum(), e)[0])
    assert torch.equal(_pools(e, mask), one(mask))


def test_displacement_is_predicted_in_the_tcp_frame():
    """Only points near the swept volume move, and their motion turns with the TCP."""
    m = _model("mlp", zero=False, seed=5)
    pts, a = _scene(B=1, N=400, seed=4)
    pred = m(pts, a)
    moved = (pred - pts).norm(dim=-1)[0]
    R, t = tcp_frame(a)
    q = (pts - t[:, None]) @ R
    from doughtrain.gripper import swept_distance
    far = swept_distance(q, a[:, 9], a[:, 10], m.gripper)[0] > m.active_radius
    assert far.any() and (moved[far] == 0).all() and (moved[~far] > 0).any()
    assert torch.allclose(vectors_to_base(q, R) + t[:, None], pts)


@pytest.fixture(scope="module")
def corresponding(tmp_path_factory):
    return write_synthetic(tmp_path_factory.mktemp("pub"), episodes=8, states_per_episode=3, n_points=64,
                           n_dense=400, test_episodes=2, corresponding=True, seed=3)


def _fit(dataset, out, steps=120, **model):
    cfg = train_config("displacement", steps=steps, eval_every=40, batch_size=8, device="cpu", emd_points=64,
                       lr=5e-3, val_fraction=0.2, input_noise_m=0.0, horizon=2)   # the unroll, fed back
    mcfg = DisplacementConfig(hidden=32, active_radius_m=0.2, max_active=64, **model)
    return fit_displacement(dataset, out, mcfg, cfg, progress=False)


def _pointwise(tm, ds, rows):
    pred = tm.predict(ds.volumetric[rows], ds.action[rows])
    err = ((pred - ds.volumetric[rows + 1]) ** 2).sum(-1).mean()
    base = ((ds.volumetric[rows] - ds.volumetric[rows + 1]) ** 2).sum(-1).mean()
    return err / base


def test_learns_the_synthetic_squeeze_where_points_correspond(corresponding, tmp_path):
    """Supervised check: point i of P_t+1 is point i of P_t squeezed, so the per-point error
    of P̂_t+1 is measurable; training with the Chamfer + EMD loss must bring it far below
    no change on the held-out test episodes."""
    run = _fit(corresponding, tmp_path / "disp")
    tm = load_model(run)
    assert tm.config["selected_on"] == "val"
    ds = load_dataset(corresponding)
    assert _pointwise(tm, ds, ds.transitions("test")) < 0.35


@pytest.fixture(scope="module")
def planar(tmp_path_factory):
    """A deformation whose mean over grasp directions is no change: only the action tells."""
    return write_synthetic(tmp_path_factory.mktemp("pub"), episodes=8, states_per_episode=3, n_points=64,
                           n_dense=400, test_episodes=2, corresponding=True, physics="planar", seed=4)


def test_no_action_control_does_not_beat_no_change(planar, tmp_path):
    ds = load_dataset(planar)
    rows = ds.transitions("test")
    control = load_model(_fit(planar, tmp_path / "control", action_input=False))
    with_action = load_model(_fit(planar, tmp_path / "action"))
    assert _pointwise(control, ds, rows) > 0.9
    assert _pointwise(with_action, ds, rows) < 0.5
