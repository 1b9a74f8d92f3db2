"""Point-cloud kernels in plain torch: farthest point sampling, kNN, ball query, Chamfer,
EMD, crowding.

No torch_cluster / pyg-lib (not installable here). All functions are batched over a
leading dimension B and return long indices into the second dimension.

Invariance used by the training loop: FPS with a fixed start index, kNN and ball query
depend only on pairwise distances, so they are unchanged by rotation about z and by
mirroring. They are computed once per dataset cloud and reused for every augmented copy.

Chamfer convention (the thesis, Achlioptas et al., pytorch3d):

    CD(A, B) = mean_a min_b |a - b|^2  +  mean_b min_a |a - b|^2

i.e. the SUM of both directions' MEAN SQUARED nearest-neighbour distances.
"""

from __future__ import annotations

import os
import threading
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import torch
from scipy.spatial import cKDTree

_POOL: tuple[int, ThreadPoolExecutor] | None = None
_POOL_LOCK = threading.Lock()


def per_sample(fn, n: int) -> list:
    """[fn(0), ..., fn(n-1)] on a small thread pool. The per-cloud scipy calls here (cKDTree,
    linear_sum_assignment) release the GIL, and training runs torch on one thread, so the
    other cores would sit idle. Each fn(i) writes only its own sample, so the result does
    not depend on the threads."""
    global _POOL
    workers = min(4, os.cpu_count() or 1)
    if n < 2 or workers < 2:
        return [fn(i) for i in range(n)]
    with _POOL_LOCK:
        if _POOL is None or _POOL[0] != os.getpid():      # a forked child gets a fresh pool
            _POOL = (os.getpid(), ThreadPoolExecutor(workers, thread_name_prefix="doughtrain-ops"))
        pool = _POOL[1]
    return list(pool.map(fn, range(n)))


def square_distance(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """(B,M,3), (B,N,3) -> (B,M,N) squared Euclidean distances (matmul form, clamped >= 0)."""
    d = (a * a).sum(-1)[:, :, None] + (b * b).sum(-1)[:, None, :] - 2.0 * a @ b.transpose(1, 2)
    return d.clamp_min_(0.0)


def gather(x: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """x (B,N,C), idx (B,...) long -> (B,...,C): x[b, idx[b, ...]]."""
    B, N, C = x.shape
    flat = idx.reshape(B, -1) + torch.arange(B, device=x.device)[:, None] * N
    return x.reshape(B * N, C)[flat.reshape(-1)].reshape(*idx.shape, C)


@torch.no_grad()
def farthest_point_sample(points: torch.Tensor, n_samples: int, start: torch.Tensor | int = 0) -> torch.Tensor:
    """(B,N,3) -> (B,n_samples) indices of a farthest point sampling.

    `start` is the first index (an int for all clouds, or a (B,) tensor). Ties go to the
    lowest index, so the result is deterministic. Coordinates are held as (B,3,N) rows
    and the distance update runs in preallocated buffers: 1024 of 100k points in about
    0.2 s on CPU (a (B,N,3) broadcast is tens of times slower at that size)."""
    B, N, _ = points.shape
    if n_samples > N:
        raise ValueError(f"cannot sample {n_samples} of {N} points")
    device = points.device
    xyz = points.transpose(1, 2).contiguous()
    rows = torch.arange(B, device=device)
    current = torch.as_tensor(start, device=device, dtype=torch.long).expand(B).clone()
    out = torch.empty(B, n_samples, dtype=torch.long, device=device)
    nearest = torch.full((B, N), float("inf"), dtype=points.dtype, device=device)
    d, tmp = torch.empty_like(nearest), torch.empty_like(nearest)
    for i in range(n_samples):
        out[:, i] = current
        c = xyz[rows, :, current][:, :, None]                 # (B,3,1)
        torch.sub(xyz[:, 0], c[:, 0], out=d).square_()
        for k in (1, 2):
            torch.sub(xyz[:, k], c[:, k], out=tmp)
            d.addcmul_(tmp, tmp)
        torch.minimum(nearest, d, out=nearest)
        current = nearest.argmax(-1)
    return out


def n_sampled(n_points: int, ratio: float) -> int:
    """How many points a ratio keeps (torch_cluster's rule: ceil(ratio * N))."""
    return max(1, int(np.ceil(ratio * n_points - 1e-9)))


@torch.no_grad()
def knn(query: torch.Tensor, points: torch.Tensor, k: int) -> torch.Tensor:
    """(B,M,3), (B,N,3) -> (B,M,min(k,N)) indices of the nearest points, nearest first.

    A query that is itself in `points` finds itself first (self is included)."""
    k = min(k, points.shape[1])
    return square_distance(query, points).topk(k, dim=-1, largest=False, sorted=True).indices


@torch.no_grad()
def ball_query(query: torch.Tensor, points: torch.Tensor, radius: float, k: int) -> torch.Tensor:
    """(B,M,3), (B,N,3) -> (B,M,min(k,N)) indices of up to k points within `radius`.

    As in PointNet++'s query_ball_point: the first k hits in index order; slots past the
    last hit repeat the first hit (harmless under max pooling). A query with no point in
    range gets its nearest point.
    """
    B, N, _ = points.shape
    k = min(k, N)
    d = square_distance(query, points)
    order = torch.arange(N, device=points.device, dtype=torch.int32)
    key = torch.where(d <= radius * radius, order, torch.tensor(N, dtype=torch.int32, device=points.device))
    hits = key.topk(k, dim=-1, largest=False, sorted=True).values.long()
    first = hits[..., :1]
    empty = first == N
    if empty.any():
        first = torch.where(empty, d.argmin(-1, keepdim=True), first)
    return torch.where(hits == N, first, hits)


@torch.no_grad()
def nearest_index(a: torch.Tensor, b: torch.Tensor, method: str = "auto") -> torch.Tensor:
    """(B,N,3), (B,M,3) -> (B,N): index into b of each point of a's nearest neighbour.

    method: "kdtree" (scipy cKDTree, CPU), "brute" (dense distance matrix), or "auto"
    (kdtree for CPU tensors, brute on accelerators)."""
    if method == "auto":
        method = "kdtree" if a.device.type == "cpu" else "brute"
    if method == "brute":
        return square_distance(a, b).argmin(-1)
    if method != "kdtree":
        raise ValueError(f"unknown nearest-neighbour method {method!r} (kdtree, brute, auto)")
    a_np = a.detach().cpu().numpy()
    b_np = b.detach().cpu().numpy()
    out = np.empty(a_np.shape[:2], dtype=np.int64)

    def one(i):
        out[i] = cKDTree(b_np[i]).query(a_np[i], k=1)[1]
    per_sample(one, a_np.shape[0])
    return torch.from_numpy(out).to(a.device)


def chamfer_distance(a: torch.Tensor, b: torch.Tensor, method: str = "auto") -> torch.Tensor:
    """(B,N,3), (B,M,3) -> (B,) Chamfer distance, sum-of-mean-squared convention.

    Nearest neighbours are found without gradients (KD-tree on CPU); the distances are
    then recomputed in torch, so value and gradient equal the brute-force minimum's."""
    ia = nearest_index(a, b, method)
    ib = nearest_index(b, a, method)
    d_ab = (a - gather(b, ia)).pow(2).sum(-1).mean(-1)
    d_ba = (b - gather(a, ib)).pow(2).sum(-1).mean(-1)
    return d_ab + d_ba


def chamfer_brute(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Reference Chamfer (sum convention) from the full difference tensor; for tests."""
    d = (a[:, :, None, :] - b[:, None, :, :]).pow(2).sum(-1)
    return d.min(2).values.mean(-1) + d.min(1).values.mean(-1)


@torch.no_grad()
def emd_assignment(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """(B,N,3), (B,N,3) -> (B,N): the index into b matched to each point of a by the exact
    optimal assignment for squared distances (scipy's linear_sum_assignment, CPU)."""
    from scipy.optimize import linear_sum_assignment
    from scipy.spatial.distance import cdist
    if a.shape != b.shape:
        raise ValueError(f"EMD needs clouds of one size, got {tuple(a.shape)} and {tuple(b.shape)}")
    a_np, b_np = a.detach().cpu().double().numpy(), b.detach().cpu().double().numpy()
    out = np.empty(a.shape[:2], dtype=np.int64)

    def one(i):
        rows, cols = linear_sum_assignment(cdist(a_np[i], b_np[i], "sqeuclidean"))
        out[i, rows] = cols
    per_sample(one, len(a_np))
    return torch.from_numpy(out).to(a.device)


def earth_movers_distance(a: torch.Tensor, b: torch.Tensor, n_points: int | None = None,
                          generator: torch.Generator | None = None) -> torch.Tensor:
    """(B,N,3), (B,N,3) -> (B,) EMD: mean squared distance under the optimal one-to-one
    matching (the same squared units as the Chamfer). The matching is found without
    gradients, then the distances are recomputed in torch (value and gradient of the exact
    EMD). With n_points < N, both clouds are first reduced to random subsets of that size
    (drawn from `generator`): a cheaper, noisier training signal (the matching costs
    O(N^3); 1024 points take ~15-40 ms per pair)."""
    if n_points is not None and n_points < a.shape[1]:
        B, N, _ = a.shape
        ia = torch.stack([torch.randperm(N, generator=generator)[:n_points] for _ in range(B)]).to(a.device)
        ib = torch.stack([torch.randperm(b.shape[1], generator=generator)[:n_points] for _ in range(B)]).to(a.device)
        a, b = gather(a, ia), gather(b, ib)
    match = emd_assignment(a, b)
    return (a - gather(b, match)).pow(2).sum(-1).mean(-1)


def nearest_other(points: torch.Tensor, method: str = "auto") -> torch.Tensor:
    """(B,N,3) -> (B,N): index of each point's nearest OTHER point of the same cloud
    (kdtree on CPU, a dense distance matrix on accelerators, as nearest_index)."""
    if method == "auto":
        method = "kdtree" if points.device.type == "cpu" else "brute"
    if method == "brute":
        d = square_distance(points, points)
        d.diagonal(dim1=-2, dim2=-1).fill_(float("inf"))
        return d.argmin(-1)
    p = points.detach().cpu().numpy()
    out = np.empty(p.shape[:2], dtype=np.int64)
    own = np.arange(p.shape[1])

    def one(i):
        idx = cKDTree(p[i]).query(p[i], k=2)[1]
        out[i] = np.where(idx[:, 0] == own, idx[:, 1], idx[:, 0])     # a duplicate may come before self
    per_sample(one, p.shape[0])
    return torch.from_numpy(out).to(points.device)


def nearest_other_distance(points: torch.Tensor, method: str = "auto") -> torch.Tensor:
    """(B,N,3) -> (B,N) distance of each point to its nearest other point; the neighbour
    is found without gradients, the distance carries them."""
    return (points - gather(points, nearest_other(points, method))).pow(2).sum(-1).clamp_min(1e-12).sqrt()


@torch.no_grad()
def median_spacing(points: torch.Tensor) -> float:
    """Median nearest-neighbour distance within each cloud of (B,N,3)."""
    return float(nearest_other_distance(points).median())


def crowding(points: torch.Tensor, h: float, method: str = "auto") -> torch.Tensor:
    """(B,N,3) -> (B,) mean over points of (1 - d/h)^2 where d, the distance to the nearest
    other point of the cloud, is below h; 0 for a cloud as evenly spread as an FPS sample.
    The Chamfer tolerates points piled together; sampled clouds never have them."""
    return (1 - nearest_other_distance(points, method) / h).clamp_min(0).pow(2).mean(-1)
