"""doughtrain.ops against brute-force references (float64, so no near-ties)."""

import math

import numpy as np
import pytest
import torch

from doughtrain import ops
from doughtrain.data import make_transforms, transform_points


def _cloud(B, N, seed=0):
    return torch.from_numpy(np.random.default_rng(seed).normal(size=(B, N, 3)) * 0.4)


def _fps_reference(p: np.ndarray, m: int, start: int) -> list[int]:
    chosen = [start]
    for _ in range(m - 1):
        d = np.min(((p[:, None] - p[chosen][None]) ** 2).sum(-1), axis=1)
        chosen.append(int(np.argmax(d)))
    return chosen


def test_fps_matches_reference():
    pts = _cloud(3, 150)
    starts = torch.tensor([0, 7, 149])
    got = ops.farthest_point_sample(pts, 40, starts)
    for b in range(3):
        assert got[b].tolist() == _fps_reference(pts[b].numpy(), 40, int(starts[b]))


def test_neighbourhoods_invariant_under_z_rotation_and_mirror():
    pts = _cloud(2, 120, seed=1)
    T, _ = make_transforms(torch.tensor([6 * 7 * math.pi / 180, 6 * 31 * math.pi / 180]), torch.tensor([True, False]))
    moved = pts @ T.double().transpose(1, 2)
    assert torch.equal(ops.farthest_point_sample(pts, 30), ops.farthest_point_sample(moved, 30))
    assert torch.equal(ops.knn(pts[:, :20], pts, 8), ops.knn(moved[:, :20], moved, 8))
    assert torch.equal(ops.ball_query(pts[:, :20], pts, 0.3, 16), ops.ball_query(moved[:, :20], moved, 0.3, 16))
    assert torch.allclose(transform_points(pts.float(), T).double(), moved, atol=1e-5)


def test_knn_matches_brute_force():
    pts, q = _cloud(2, 100, 2), _cloud(2, 30, 3)
    got = ops.knn(q, pts, 7)
    d = ((q[:, :, None] - pts[:, None]) ** 2).sum(-1).numpy()
    want = np.argsort(d, axis=-1, kind="stable")[..., :7]
    assert np.array_equal(got.numpy(), want)
    assert ops.knn(q, pts[:, :5], 7).shape == (2, 30, 5)   # k capped at N


def test_ball_query_matches_brute_force():
    pts, q = _cloud(2, 100, 4), _cloud(2, 25, 5)
    r, k = 0.35, 6
    got = ops.ball_query(q, pts, r, k).numpy()
    d = ((q[:, :, None] - pts[:, None]) ** 2).sum(-1).numpy()
    for b in range(2):
        for i in range(25):
            hits = np.flatnonzero(d[b, i] <= r * r)[:k]
            if len(hits) == 0:
                want = [int(np.argmin(d[b, i]))] * k
            else:
                want = list(hits) + [hits[0]] * (k - len(hits))
            assert got[b, i].tolist() == want


@pytest.mark.parametrize("method", ["kdtree", "brute"])
def test_chamfer_matches_brute_force_value_and_gradient(method):
    a0, b0 = _cloud(3, 60, 6), _cloud(3, 45, 7)
    a1, b1 = a0.clone().requires_grad_(), b0.clone().requires_grad_()
    a2, b2 = a0.clone().requires_grad_(), b0.clone().requires_grad_()
    fast = ops.chamfer_distance(a1, b1, method)
    ref = ops.chamfer_brute(a2, b2)
    assert torch.allclose(fast, ref, rtol=1e-12, atol=1e-12)
    (fast * torch.tensor([1.0, 2.0, 3.0], dtype=torch.float64)).sum().backward()
    (ref * torch.tensor([1.0, 2.0, 3.0], dtype=torch.float64)).sum().backward()
    assert torch.allclose(a1.grad, a2.grad, atol=1e-12)
    assert torch.allclose(b1.grad, b2.grad, atol=1e-12)


def test_chamfer_convention_is_sum_of_mean_squared():
    a = torch.tensor([[[0.0, 0, 0], [1.0, 0, 0]]])
    b = torch.tensor([[[0.0, 0, 0]]])
    # a->b: mean(0, 1) = 0.5; b->a: 0  => 0.5 (squared distances, means, summed)
    assert ops.chamfer_distance(a, b).item() == pytest.approx(0.5)
    assert ops.chamfer_distance(a * 2, b).item() == pytest.approx(2.0)


def test_local_volume_change_is_zero_for_rigid_motion_and_measures_compression():
    g = torch.Generator().manual_seed(0)
    p = torch.rand(2, 400, 3, generator=g, dtype=torch.float64)
    assert torch.equal(ops.local_volume_change(p, p), torch.zeros(2, 400, dtype=torch.float64))
    r = torch.linalg.qr(torch.randn(3, 3, generator=g, dtype=torch.float64))[0]
    r = r * torch.sign(torch.linalg.det(r))
    assert ops.local_volume_change(p, p @ r.T + 0.3).abs().max() < 1e-9
    # volume-preserving shear-and-stretch: 0; squeezing one axis to 0.8: -0.2 everywhere
    assert ops.local_volume_change(p, p * torch.tensor([1.25, 0.8, 1.0], dtype=torch.float64)).abs().max() < 1e-9
    squeezed = ops.local_volume_change(p, p * torch.tensor([0.8, 1.0, 1.0], dtype=torch.float64))
    assert torch.allclose(squeezed, torch.full_like(squeezed, -0.2))
    # a flat neighbourhood has no volume: 0, not NaN
    flat = p.clone()
    flat[..., 2] = 0
    assert torch.equal(ops.local_volume_change(flat, 2 * flat), torch.zeros(2, 400, dtype=torch.float64))


def test_local_volume_change_gradient_pushes_crowded_points_apart():
    # a point pulled towards its neighbours shrinks its neighbourhood; descending the loss moves it back out
    g = torch.Generator().manual_seed(1)
    p = torch.rand(1, 200, 3, generator=g, dtype=torch.float64)
    moved = p.clone()
    moved[0, :100] = 0.5 + 0.7 * (p[0, :100] - 0.5)      # half the cloud contracted towards the centre
    moved.requires_grad_(True)
    loss = ops.local_volume_change(p, moved).pow(2).mean()
    loss.backward()
    assert loss.item() > 0
    outward = ((moved[0, :100] - 0.5) * -moved.grad[0, :100]).sum(-1)
    assert (outward > 0).float().mean() > 0.6
