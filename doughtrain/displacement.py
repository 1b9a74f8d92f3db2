"""The displacement dynamics model: P̂_t+1 = P_t + Δ(P_t, gripper).

Each point of P_t moves by a displacement computed from its coordinates in the gripper's
(TCP) frame, as in RoboCraft / RoboCook / AdaptiGraph (the current particles are kept and
the gripper enters as geometry in the cloud's frame), instead of a next state decoded from
a global latent (capped by the autoencoder's reconstruction error).

    q_i = R^T (p_i - t)                        TCP-frame coordinates (doughtrain.gripper)
    x_i = [q_i, push_i, local_i | h_i, d_swept_i, d_closed_i, d_open_i, inside_i, spread_i]
    c   = [g_tcp | w_before, w_min, t_z, swept fraction]        (per grasp)
    Δq_i = head(backbone(x_i, c))               (B, M, 3), last layer zero-initialised
    p̂_i = p_i + R Δq_i

Symmetry by construction:
  - rotations about a vertical axis and horizontal shifts move the cloud and the TCP
    together, so q, the distances and the height are unchanged; Δ is predicted in the TCP
    frame and rotated back, so it turns with them;
  - the finger swap (R -> R diag(-1,-1,1), the same gripper) and the mirror (the
    augmentation's R -> T R diag(1,-1,1)) act on the TCP-frame vectors as sign flips S of
    x and/or y. The network is averaged over the four flips,
        Δq(x) = 1/4 Σ_S S f(S x),
    which is exactly equivariant: Δq(S x) = S Δq(x).
  - with the last layer zero-initialised, Δ = 0 and the model is no change, bit for bit.

Locality: only points within `active_radius_m` of the swept volume move (at most
`max_active` of them, nearest first); the rest keep Δ = 0 exactly. The simulated squeeze
moves no material farther than 25 mm from the swept volume, and on real dough the far
field is resampling noise that no prediction can remove.

Backbones (one config each, in BACKBONES):
  mlp    a shared per-point MLP, max pooling over the active points (all of them, and
         those on each finger's side), a head on [point, pooled] (PointNet segmentation
         style)
  graph  the same, with message passing before the pooling: EdgeConv rounds over a kNN
         graph of the active dough points (relative positions as edge features) and
         dough <- finger edges from each point to its nearest finger particles on the
         fingers' path (open, half closed, closed)

The no-action control (`action_input=False`) sees only the cloud: its frame is the
cloud's centroid at platform height with the base frame's axes, there are no gripper
features, and every point is active.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np
import torch
from scipy.spatial import cKDTree
from torch import nn

from . import ops
from .gripper import (Gripper, finger_particles_tcp, finger_signed_distance, push_prior_tcp, swept_distance,
                      tcp_frame, to_tcp, vectors_to_base, widths)
from .layers import mlp

FLIPS = torch.tensor([[1.0, 1.0, 1.0], [-1.0, 1.0, 1.0], [1.0, -1.0, 1.0], [-1.0, -1.0, 1.0]])
N_VEC, N_SCALAR, N_GVEC, N_GSCALAR = 3, 6, 1, 4   # per point: 3 vectors, 6 scalars; per grasp: 1 vector, 4 scalars


@dataclass
class DisplacementConfig:
    backbone: str = "mlp"              # "mlp" | "graph" (BACKBONES)
    hidden: int = 64                    # width of every layer
    depth: int = 2                      # Linear layers of the point encoder and of the head
    action_input: bool = True           # False: the no-action control
    active_radius_m: float = 0.015      # points farther from the swept volume keep Δ = 0
    max_active: int = 512               # at most this many points move (nearest to the swept volume first)
    knn: int = 8                        # neighbours of the local-geometry features and the graph
    finger_knn: int = 6                 # graph: finger particles per point
    rounds: int = 2                     # graph: message-passing rounds
    finger_fractions: tuple[float, ...] = (0.0, 0.5, 1.0)   # graph: finger particles open .. closed
    symmetrise: bool = True             # average over the four x/y sign flips (exact equivariance)
    side_pool: bool = True              # also pool each finger's side (TCP y > 0, y < 0) separately
    # Filled by fit_dynamics from the dataset (the model works in the normaliser's units):
    gripper_m: dict = field(default_factory=lambda: {"finger_radius": 0.009, "z_top": -0.045, "z_tip": 0.010})
    scale: float = 1.0                  # metres per normalised unit

    def __post_init__(self):
        if self.backbone not in BACKBONES:
            raise ValueError(f"unknown backbone {self.backbone!r}; choose one of {', '.join(BACKBONES)}")
        self.finger_fractions = tuple(self.finger_fractions)

    def to_dict(self) -> dict:
        return asdict(self)


@torch.no_grad()
def knn_active(q: torch.Tensor, mask: torch.Tensor, k: int) -> tuple[torch.Tensor, torch.Tensor]:
    """(B,M,3), (B,M) -> (B,M,k) indices of each point's k nearest other active points
    (scipy cKDTree) and their validity; missing neighbours point at the point itself."""
    B, M, _ = q.shape
    idx = torch.arange(M, device=q.device).expand(B, M)[..., None].repeat(1, 1, k)
    valid = torch.zeros(B, M, k, dtype=torch.bool, device=q.device)
    qn, mn = q.detach().cpu().numpy(), mask.cpu().numpy()

    def one(b):
        act = np.flatnonzero(mn[b])
        kk = min(k, len(act) - 1)
        if kk <= 0:
            return None
        return act, kk, cKDTree(qn[b, act]).query(qn[b, act], k=kk + 1)[1]
    for b, found in enumerate(ops.per_sample(one, B)):
        if found is not None:
            act, kk, j = found
            rows = torch.from_numpy(act).to(q.device)
            idx[b, rows, :kk] = torch.from_numpy(act[j[:, 1:]]).to(q.device)
            valid[b, rows, :kk] = True
    return idx, valid


class MLPBackbone(nn.Module):
    """Per-point MLP; no neighbourhood."""

    def __init__(self, cfg: DisplacementConfig):
        super().__init__()

    def forward(self, e, q, mask, nbr, fingers):
        return e


class EdgeRound(nn.Module):
    """One message-passing round, EdgeConv with a one-layer message:
        m_i = max_j relu(A e_i + B e_j + C (q_j - q_i)),   e_i <- e_i + MLP([e_i, m_i]).
    A e_i and B e_j are computed per node and gathered, so an edge costs one addition."""

    def __init__(self, h: int, extra: int):
        super().__init__()
        self.own = nn.Linear(h, h)
        self.other = nn.Linear(h, h, bias=False)
        self.rel = nn.Linear(extra, h, bias=False)
        self.update = mlp(2 * h, h, h)

    def forward(self, e, rel, e_other, idx):
        """e (B,M,h); rel (B,M,k,3); e_other (B,K,h) the senders, idx (B,M,k) into them.
        A missing neighbour is the point itself (a self-loop, harmless under the max)."""
        m = self.own(e)[:, :, None] + ops.gather(self.other(e_other), idx) + self.rel(rel)
        return e + self.update(torch.cat([e, torch.relu(m).max(2).values], -1))


class GraphBackbone(nn.Module):
    """EdgeConv over the kNN graph of the active points, and dough <- finger edges."""

    def __init__(self, cfg: DisplacementConfig):
        super().__init__()
        h = cfg.hidden
        self.dough = nn.ModuleList([EdgeRound(h, 3) for _ in range(cfg.rounds)])
        self.finger_embed = mlp(1, h, h, last_relu=True) if cfg.action_input else None
        self.finger = nn.ModuleList([EdgeRound(h, 3) for _ in range(cfg.rounds)]) if cfg.action_input else None

    def forward(self, e, q, mask, nbr, fingers):
        rel = ops.gather(q, nbr) - q[:, :, None]
        for i, layer in enumerate(self.dough):
            e = layer(e, rel, e, nbr)
            if fingers is not None:
                f_pos, f_frac, f_idx = fingers                  # (B,F,3), (B,F,1), (B,M,kf)
                f_rel = ops.gather(f_pos, f_idx) - q[:, :, None]
                e = self.finger[i](e, f_rel, self.finger_embed(f_frac), f_idx)
        return e


BACKBONES = {"mlp": MLPBackbone, "graph": GraphBackbone}


def _pools(e: torch.Tensor, mask: torch.Tensor, y: torch.Tensor | None = None) -> torch.Tensor:
    """Max pools of e (B,M,h) over the points where mask (B,M) holds and, given y (B,M), over
    those of them with y > 0 and with y < 0: (B,h) or (B,3h), 0 where no point is.

    The pool over every point is the larger of the two sides' (and of the rare points at
    y == 0), so the features are masked twice, not three times (a training step ~5 % faster)."""
    def raw(m):
        return e.masked_fill(~m[..., None], float("-inf")).max(1).values

    if y is None:
        return raw(mask).nan_to_num(0.0, neginf=0.0)
    pos, neg = raw(mask & (y > 0)), raw(mask & (y < 0))
    every = torch.maximum(pos, neg)
    on_axis = mask & (y == 0)
    if on_axis.any():
        every = torch.maximum(every, raw(on_axis))
    return torch.cat([every, pos, neg], -1).nan_to_num(0.0, neginf=0.0)


class DisplacementModel(nn.Module):
    def __init__(self, cfg: DisplacementConfig):
        super().__init__()
        self.cfg = cfg
        h = cfg.hidden
        n_in = 3 * N_VEC + N_SCALAR + 3 * N_GVEC + N_GSCALAR
        self.encoder = mlp(n_in, *([h] * cfg.depth), last_relu=True)
        self.backbone = BACKBONES[cfg.backbone](cfg)
        self.head = mlp((4 if cfg.side_pool else 2) * h, *([h] * (cfg.depth - 1)), 3)
        last = self.head[-1]
        nn.init.zeros_(last.weight)
        nn.init.zeros_(last.bias)
        self.register_buffer("flips", FLIPS if cfg.symmetrise else FLIPS[:1], persistent=False)
        self.gripper = Gripper.from_dict(cfg.gripper_m).scaled(1.0 / cfg.scale)
        self.active_radius = cfg.active_radius_m / cfg.scale

    # ------------------------------------------------------------------ geometry (no grad)

    def frame(self, points, action):
        """(R, t) of the frame the features and Δ live in."""
        if self.cfg.action_input:
            return tcp_frame(action)
        t = points.mean(1) * torch.tensor([1.0, 1.0, 0.0]).to(points)
        return torch.eye(3).to(points).expand(len(points), 3, 3), t

    def select(self, points, action, q):
        """Indices (B,M) of the points allowed to move, nearest to the swept volume first,
        and their mask (B,M)."""
        B, N, _ = q.shape
        if not self.cfg.action_input:
            idx = torch.arange(N, device=q.device).expand(B, N)
            return idx, torch.ones(B, N, dtype=torch.bool, device=q.device)
        d = swept_distance(q, *widths(action), self.gripper)
        m = min(self.cfg.max_active, N)
        active = (d <= self.active_radius).sum(1).max().clamp_min(1).item()
        m = min(m, int(active))
        dist, idx = d.topk(m, dim=1, largest=False, sorted=True)
        return idx, dist <= self.active_radius

    def features(self, points, action, q, idx, mask):
        """Per-point vector (B,M,3,3) and scalar (B,M,6) features, per-grasp vector (B,1,3)
        and scalar (B,4) features, the kNN graph (B,M,k) and the finger particles."""
        B = len(q)
        qa = ops.gather(q, idx)
        h = ops.gather(points[..., 2:3], idx)                                # height in the base frame
        nbr, valid = knn_active(qa, mask, self.cfg.knn)
        rel = ops.gather(qa, nbr) - qa[:, :, None]
        w = valid.to(qa.dtype)
        denom = w.sum(-1, keepdim=True).clamp_min(1)
        local = (rel * w[..., None]).sum(2) / denom
        spread = (rel.pow(2).sum(-1).clamp_min(1e-12).sqrt() * w).sum(-1, keepdim=True) / denom
        if self.cfg.action_input:
            g = self.gripper
            w_open, w_min = widths(action)
            push = push_prior_tcp(qa, w_open, w_min, g) - qa
            d_sw = swept_distance(qa, w_open, w_min, g)
            scal = torch.stack([h[..., 0], d_sw, finger_signed_distance(qa, w_min, g),
                                finger_signed_distance(qa, w_open, g), (d_sw <= 0).float(), spread[..., 0]], -1)
            R, t = tcp_frame(action)
            gvec = R[:, 2:3, :]                                               # base z in the TCP frame: row 2 of R
            inside = (swept_distance(q, w_open, w_min, g) <= 0).float().mean(1)
            gscal = torch.stack([w_open, w_min, t[:, 2], inside], -1)
            fingers = self._fingers(qa, w_open, w_min) if self.cfg.backbone == "graph" else None
        else:
            push = torch.zeros_like(qa)
            scal = torch.cat([h, torch.zeros_like(h).expand(-1, -1, 4), spread], -1)
            gvec = q.new_zeros(B, 1, 3)
            gscal = q.new_zeros(B, N_GSCALAR)
            fingers = None
        vec = torch.stack([qa, push, local], 2)                               # (B,M,3,3)
        return vec, scal, gvec, gscal, nbr, fingers

    def _fingers(self, qa, w_open, w_min):
        g, out, frac = self.gripper, [], []
        for b in range(len(qa)):
            parts = [finger_particles_tcp(g, w_open[b] + f * (w_min[b] - w_open[b])).to(qa) for f in self.cfg.finger_fractions]
            out.append(torch.cat(parts))
            frac.append(torch.cat([torch.full((len(p), 1), f) for p, f in zip(parts, self.cfg.finger_fractions)]))
        f_pos, f_frac = torch.stack(out), torch.stack(frac).to(qa)
        f_idx = ops.knn(qa, f_pos, self.cfg.finger_knn)
        return f_pos, f_frac, f_idx

    # ---------------------------------------------------------------------------- forward

    def displacement_tcp(self, vec, scal, gvec, gscal, mask, nbr, fingers):
        """Δq (B,M,3) in the frame, averaged over the sign flips."""
        B, M = scal.shape[:2]
        S = self.flips.to(vec)                                                # (G,3)
        G = len(S)
        rep = lambda x: x.repeat_interleave(G, 0)  # noqa: E731
        s_b = S.repeat(B, 1)                                                   # (B*G,3): batch-major
        v = rep(vec) * s_b[:, None, None, :]
        gv = rep(gvec) * s_b[:, None, :]
        x = torch.cat([v.flatten(2), rep(scal), gv.flatten(1)[:, None].expand(-1, M, -1),
                       rep(gscal)[:, None].expand(-1, M, -1)], -1)
        m = rep(mask)
        f = None
        if fingers is not None:
            f_pos, f_frac, f_idx = fingers
            f = (rep(f_pos) * s_b[:, None, :], rep(f_frac), rep(f_idx))
        e = self.encoder(x)
        e = self.backbone(e, v[:, :, 0], m, rep(nbr), f)
        # every point, and (side_pool) the finger at +y and the one at -y (in this flip)
        pooled = _pools(e, m, v[:, :, 0, 1] if self.cfg.side_pool else None)     # (B*G, k*h)
        out = self.head[1:](self._head_in(e, pooled)) * s_b[:, None, :]
        return out.view(B, G, M, 3).mean(1)

    def _head_in(self, e, pooled):
        """The head's first layer on [e_i, pooled] without repeating `pooled` per point: its
        weight splits into the point's columns and the pooled ones, and the pooled product is
        made once per sample (the per-point product is 4x smaller; a training step 0.46 -> 0.34 s)."""
        first, h = self.head[0], e.shape[-1]
        own = nn.functional.linear(e, first.weight[:, :h])
        return own + nn.functional.linear(pooled, first.weight[:, h:], first.bias)[:, None]

    def forward(self, points, action):
        """(B,N,3) normalised points, (B,11) normalised actions -> P̂_t+1 (B,N,3)."""
        with torch.no_grad():
            R, t = self.frame(points.detach(), action)
        q = to_tcp(points, R, t)
        with torch.no_grad():
            idx, mask = self.select(points, action, q.detach())
        vec, scal, gvec, gscal, nbr, fingers = self.features(points, action, q, idx, mask)
        dq = self.displacement_tcp(vec, scal, gvec, gscal, mask, nbr, fingers) * mask[..., None]
        delta = torch.zeros_like(points).scatter(1, idx[..., None].expand(-1, -1, 3), dq)
        return points + vectors_to_base(delta, R)
