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


@pytest.mark.parametrize("method", ["kdtree", "brute"])
def test_crowding_is_zero_for_an_even_cloud_and_pushes_piled_points_apart(method):
    axis = torch.arange(6, dtype=torch.float64)
    grid = torch.stack(torch.meshgrid(axis, axis, axis, indexing="ij"), -1).reshape(1, -1, 3)   # spacing 1
    assert ops.median_spacing(grid) == 1.0
    assert ops.crowding(grid, 0.9, method).item() == 0.0
    piled = grid.clone()
    piled[0, 1] = torch.tensor([0.3, 0.0, 0.0], dtype=torch.float64)     # 0.3 from point 0, 0.7 from (1, 0, 0)
    piled.requires_grad_(True)
    loss = ops.crowding(piled, 0.9, method)
    expected = (2 * (1 - 0.3 / 0.9) ** 2 + (1 - 0.7 / 0.9) ** 2) / 216
    assert torch.isclose(loss, torch.tensor(expected, dtype=torch.float64))
    loss.backward()
    assert piled.grad[0, 1, 0] < 0 < piled.grad[0, 0, 0]       # descending moves them apart along x


def test_per_sample_keeps_order_and_the_threaded_kernels_match_one_at_a_time():
    assert ops.per_sample(lambda i: i * i, 7) == [0, 1, 4, 9, 16, 25, 36]
    a, b = _cloud(6, 300, 1), _cloud(6, 300, 2)
    together = ops.nearest_index(a, b, "kdtree"), ops.nearest_other(a, "kdtree"), ops.emd_assignment(a[:, :64], b[:, :64])
    alone = [(ops.nearest_index(a[i:i + 1], b[i:i + 1], "kdtree"), ops.nearest_other(a[i:i + 1], "kdtree"),
              ops.emd_assignment(a[i:i + 1, :64], b[i:i + 1, :64])) for i in range(6)]
    for k in range(3):
        assert torch.equal(together[k], torch.cat([x[k] for x in alone]))
