"""Encoders, decoders, the autoencoder and the dynamics model (thesis appendix A.2).

Every encoder has the same two methods:
    neighbourhoods(points) -> dict of index tensors (or None)   # no grad, cacheable
    forward(points, nbrs=None) -> (B, latent)                    # computes nbrs if None
so the training loop can compute sampling/grouping indices once per dataset cloud and
reuse them across augmentations (they are invariant to z-rotation and mirroring).

Defaults are the thesis sizes. MLP(l1, ..., ld) means Linear layers with ReLU between
them and none after the last, as in A.2.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import torch
from torch import nn

from . import ops
from .displacement import BACKBONES, DisplacementConfig, DisplacementModel
from .layers import mlp


# ------------------------------------------------------------------------------ PointNet


@dataclass
class PointNetConfig:
    latent_size: int = 256
    widths: tuple[int, ...] = (64, 128, 256)   # FC(3,64) FC(64,128) FC(128,256) FC(256,latent)


class PointNetEncoder(nn.Module):
    """Shared per-point MLP, then global max pooling."""

    def __init__(self, cfg: PointNetConfig):
        super().__init__()
        self.cfg = cfg
        self.net = mlp(3, *cfg.widths, cfg.latent_size)

    def neighbourhoods(self, points):
        return None

    def forward(self, points, nbrs=None):
        return self.net(points).max(dim=1).values


# ---------------------------------------------------------------------------- PointNet++


@dataclass
class SetAbstraction:
    ratio: float
    radius: float
    widths: tuple[int, ...]      # MLP(in + 3, *widths)


@dataclass
class PointNet2Config:
    latent_size: int = 256
    stages: tuple[SetAbstraction, ...] = (
        SetAbstraction(0.5, 0.1, (32, 32, 64, 64)),
        SetAbstraction(0.4, 0.2, (64, 64, 128, 128)),
        SetAbstraction(0.1, 0.4, (128, 128, 256, 256)),
    )
    global_widths: tuple[int, ...] = (256, 512, 512)   # GlobalSA MLP(256 + 3, 256, 512, 512, latent)
    max_neighbours: int = 64                             # PyG's radius(max_num_neighbors=64)

    def __post_init__(self):
        self.stages = tuple(s if isinstance(s, SetAbstraction) else SetAbstraction(**s) for s in self.stages)


class PointNet2Encoder(nn.Module):
    """PyG-style PointNet++: SA = FPS -> ball query -> MLP([x_j, p_j - p_i]) -> max;
    global SA = MLP([x, p]) -> max. The input features are the coordinates (x = pos)."""

    def __init__(self, cfg: PointNet2Config):
        super().__init__()
        self.cfg = cfg
        c, self.stage_mlps = 3, nn.ModuleList()
        for s in cfg.stages:
            self.stage_mlps.append(mlp(c + 3, *s.widths))
            c = s.widths[-1]
        self.global_mlp = mlp(c + 3, *cfg.global_widths, cfg.latent_size)

    @torch.no_grad()
    def neighbourhoods(self, points):
        out, pos = {}, points
        for i, s in enumerate(self.cfg.stages):
            centre = ops.farthest_point_sample(pos, ops.n_sampled(pos.shape[1], s.ratio))
            centre_pos = ops.gather(pos, centre)
            out[f"sa{i}_centre"] = centre
            out[f"sa{i}_group"] = ops.ball_query(centre_pos, pos, s.radius, self.cfg.max_neighbours)
            pos = centre_pos
        return out

    def forward(self, points, nbrs=None):
        nbrs = self.neighbourhoods(points) if nbrs is None else nbrs
        x = pos = points
        for i, net in enumerate(self.stage_mlps):
            centre_pos = ops.gather(pos, nbrs[f"sa{i}_centre"])
            group = nbrs[f"sa{i}_group"]
            rel = ops.gather(pos, group) - centre_pos[:, :, None]
            x = net(torch.cat([ops.gather(x, group), rel], -1)).max(dim=2).values
            pos = centre_pos
        return self.global_mlp(torch.cat([x, pos], -1)).max(dim=1).values


# ----------------------------------------------------------------------- Point Transformer


@dataclass
class PointTransformerConfig:
    latent_size: int = 256
    dims: tuple[int, ...] = (32, 64, 128, 256)   # MLP(3,32) TB(32) TD(32,64) TB(64) ... TD(256, latent)
    down_k: tuple[int, ...] = (16, 16, 32, 64)   # k of each TransitionDown
    down_ratio: float = 0.25
    block_k: int = 16                             # kNN graph of each TransformerBlock (self included)
    hidden: int = 64                              # pos_nn MLP(3, 64, C), attn_nn MLP(C, 64, C)


class TransformerBlock(nn.Module):
    """PyG example's block: lin_in -> PointTransformerConv (vector attention) -> lin_out."""

    def __init__(self, channels: int, hidden: int):
        super().__init__()
        self.lin_in = nn.Linear(channels, channels)
        self.lin_out = nn.Linear(channels, channels)
        self.lin_value = nn.Linear(channels, channels, bias=False)
        self.lin_src = nn.Linear(channels, channels, bias=False)
        self.lin_dst = nn.Linear(channels, channels, bias=False)
        self.pos_nn = mlp(3, hidden, channels, last_relu=True)
        self.attn_nn = mlp(channels, hidden, channels, last_relu=True)

    def forward(self, x, pos, group):
        h = torch.relu(self.lin_in(x))
        delta = self.pos_nn(pos[:, :, None] - ops.gather(pos, group))            # (B,N,K,C)
        logits = self.attn_nn(self.lin_dst(h)[:, :, None] - ops.gather(self.lin_src(h), group) + delta)
        attn = torch.softmax(logits, dim=2)
        out = (attn * (ops.gather(self.lin_value(h), group) + delta)).sum(2)
        return torch.relu(self.lin_out(out))


class TransitionDown(nn.Module):
    """FPS to ratio * N centres, kNN among the previous points, MLP([p_j - p_i, x_j]) -> max."""

    def __init__(self, c_in: int, c_out: int):
        super().__init__()
        self.net = mlp(3 + c_in, c_out, last_relu=True)

    def forward(self, x, pos, centre, group):
        centre_pos = ops.gather(pos, centre)
        rel = ops.gather(pos, group) - centre_pos[:, :, None]
        return self.net(torch.cat([rel, ops.gather(x, group)], -1)).max(dim=2).values, centre_pos


class PointTransformerEncoder(nn.Module):
    def __init__(self, cfg: PointTransformerConfig):
        super().__init__()
        if len(cfg.down_k) != len(cfg.dims):
            raise ValueError("PointTransformerConfig: one down_k per TransitionDown (len(dims))")
        self.cfg = cfg
        self.mlp_in = mlp(3, cfg.dims[0], last_relu=True)
        outs = list(cfg.dims[1:]) + [cfg.latent_size]
        self.blocks = nn.ModuleList([TransformerBlock(c, cfg.hidden) for c in cfg.dims])
        self.downs = nn.ModuleList([TransitionDown(a, b) for a, b in zip(cfg.dims, outs)])

    @torch.no_grad()
    def neighbourhoods(self, points):
        out, pos = {}, points
        for i, k in enumerate(self.cfg.down_k):
            out[f"tb{i}"] = ops.knn(pos, pos, self.cfg.block_k)
            centre = ops.farthest_point_sample(pos, ops.n_sampled(pos.shape[1], self.cfg.down_ratio))
            centre_pos = ops.gather(pos, centre)
            out[f"td{i}_centre"] = centre
            out[f"td{i}_group"] = ops.knn(centre_pos, pos, k)
            pos = centre_pos
        return out

    def forward(self, points, nbrs=None):
        nbrs = self.neighbourhoods(points) if nbrs is None else nbrs
        pos = points
        x = self.mlp_in(points)
        for i, (block, down) in enumerate(zip(self.blocks, self.downs)):
            x = block(x, pos, nbrs[f"tb{i}"])
            x, pos = down(x, pos, nbrs[f"td{i}_centre"], nbrs[f"td{i}_group"])
        return x.mean(dim=1)


# ------------------------------------------------------------------------------ decoders


@dataclass
class MLPDecoderConfig:
    latent_size: int = 256
    n_points: int = 1024
    widths: tuple[int, ...] = (256, 512, 1024)   # FC(latent,256) FC(256,512) FC(512,1024) FC(1024, 3N)


class MLPDecoder(nn.Module):
    """The thesis decoder: one MLP to all 3N coordinates."""

    def __init__(self, cfg: MLPDecoderConfig):
        super().__init__()
        self.cfg = cfg
        self.net = mlp(cfg.latent_size, *cfg.widths, 3 * cfg.n_points)

    def forward(self, z):
        return self.net(z).view(len(z), self.cfg.n_points, 3)


@dataclass
class FoldingDecoderConfig:
    latent_size: int = 256
    n_points: int = 1024
    hidden: int = 256
    seed_shape: str = "ball"    # "ball" (volumetric clouds) or "sphere" (shells)


def seed_points(n: int, shape: str) -> torch.Tensor:
    """Fixed, evenly spread seed points: a Fibonacci sphere, or a ball filled by FPS."""
    if shape == "sphere":
        i = torch.arange(n, dtype=torch.float64) + 0.5
        z = 1 - 2 * i / n
        phi = math.pi * (1 + 5 ** 0.5) * i
        r = (1 - z * z).sqrt()
        return torch.stack([r * torch.cos(phi), r * torch.sin(phi), z], -1).float()
    if shape == "ball":
        g = torch.Generator().manual_seed(0)
        cand = torch.rand(8 * n, 3, generator=g, dtype=torch.float64) * 2 - 1
        cand = cand[cand.norm(dim=-1) <= 1][None]
        return ops.gather(cand, ops.farthest_point_sample(cand, n))[0].float()
    raise ValueError(f"unknown seed_shape {shape!r} (ball, sphere)")


class FoldingDecoder(nn.Module):
    """FoldingNet-style decoder: two folds of fixed seed points conditioned on z.

    fold 1: p1 = MLP([z, seed]); fold 2: p2 = p1 + MLP([z, p1]) (a residual refinement).
    Each point is a function of the same shared MLP, so the decoder has far fewer weights
    than the MLP decoder and its output is an organised, evenly covered surface/volume.
    The concat's latent part is one matmul per cloud (W [z, s] = W_z z + W_s s)."""

    def __init__(self, cfg: FoldingDecoderConfig):
        super().__init__()
        self.cfg = cfg
        h = cfg.hidden
        self.register_buffer("seeds", seed_points(cfg.n_points, cfg.seed_shape))
        self.fold1_z, self.fold1_p = nn.Linear(cfg.latent_size, h), nn.Linear(3, h, bias=False)
        self.fold1 = mlp(h, h, 3)
        self.fold2_z, self.fold2_p = nn.Linear(cfg.latent_size, h), nn.Linear(3, h, bias=False)
        self.fold2 = mlp(h, h, 3)

    def forward(self, z):
        h = torch.relu(self.fold1_z(z)[:, None] + self.fold1_p(self.seeds)[None])
        p1 = self.fold1(h)
        h = torch.relu(self.fold2_z(z)[:, None] + self.fold2_p(p1))
        return p1 + self.fold2(h)


ENCODERS = {
    "pointnet": (PointNetConfig, PointNetEncoder),
    "pointnet2": (PointNet2Config, PointNet2Encoder),
    "point-transformer": (PointTransformerConfig, PointTransformerEncoder),
}
DECODERS = {
    "mlp": (MLPDecoderConfig, MLPDecoder),
    "folding": (FoldingDecoderConfig, FoldingDecoder),
}


# ------------------------------------------------------------------------- autoencoder


@dataclass
class AutoEncoderConfig:
    encoder: str = "pointnet"
    decoder: str = "mlp"
    encoder_config: object = None   # the encoder's own config dataclass (default sizes if None)
    decoder_config: object = None

    def __post_init__(self):
        if self.encoder not in ENCODERS:
            raise ValueError(f"unknown encoder {self.encoder!r}; choose one of {', '.join(ENCODERS)}")
        if self.decoder not in DECODERS:
            raise ValueError(f"unknown decoder {self.decoder!r}; choose one of {', '.join(DECODERS)}")
        ecls, dcls = ENCODERS[self.encoder][0], DECODERS[self.decoder][0]
        if self.encoder_config is None:
            self.encoder_config = ecls()
        elif isinstance(self.encoder_config, dict):
            self.encoder_config = ecls(**_tuples(self.encoder_config))
        if self.decoder_config is None:
            self.decoder_config = dcls()
        elif isinstance(self.decoder_config, dict):
            self.decoder_config = dcls(**_tuples(self.decoder_config))
        if self.encoder_config.latent_size != self.decoder_config.latent_size:
            raise ValueError("encoder and decoder latent_size differ")

    @property
    def latent_size(self) -> int:
        return self.encoder_config.latent_size

    def to_dict(self) -> dict:
        return {"encoder": self.encoder, "decoder": self.decoder,
                "encoder_config": asdict(self.encoder_config), "decoder_config": asdict(self.decoder_config)}


def _tuples(d: dict) -> dict:
    """JSON lists back to tuples (config fields are tuples)."""
    return {k: tuple(_tuples(x) if isinstance(x, dict) else x for x in v) if isinstance(v, list) else v
            for k, v in d.items()}


def autoencoder_config(encoder: str = "pointnet", decoder: str = "mlp", latent_size: int = 256,
                       n_points: int = 1024, cloud: str = "volumetric") -> AutoEncoderConfig:
    """Thesis default sizes for a given encoder/decoder, latent size and cloud size."""
    ecfg = ENCODERS[encoder][0](latent_size=latent_size) if encoder in ENCODERS else None
    extra = {"seed_shape": "sphere" if cloud == "shell" else "ball"} if decoder == "folding" else {}
    dcfg = DECODERS[decoder][0](latent_size=latent_size, n_points=n_points, **extra) if decoder in DECODERS else None
    return AutoEncoderConfig(encoder, decoder, ecfg, dcfg)


class AutoEncoder(nn.Module):
    def __init__(self, cfg: AutoEncoderConfig):
        super().__init__()
        self.cfg = cfg
        self.encoder = ENCODERS[cfg.encoder][1](cfg.encoder_config)
        self.decoder = DECODERS[cfg.decoder][1](cfg.decoder_config)

    def neighbourhoods(self, points):
        return self.encoder.neighbourhoods(points)

    def forward(self, points, nbrs=None):
        return self.decoder(self.encoder(points, nbrs))


# ---------------------------------------------------------------------------- dynamics


@dataclass
class DynamicsConfig:
    action_size: int = 11
    action_widths: tuple[int, ...] = (32, 32)        # Action-MLP: MLP(11, 32, 32)
    global_widths: tuple[int, ...] = (64, 128)       # Global-MLP: MLP(latent + 32, 64, 128, latent)
    residual: bool = False   # beyond the thesis: predict z_t+1 = z_t + Global-MLP(...)


@dataclass
class DynamicsModelConfig:
    autoencoder: AutoEncoderConfig = field(default_factory=AutoEncoderConfig)
    dynamics: DynamicsConfig = field(default_factory=DynamicsConfig)

    def to_dict(self) -> dict:
        return {"autoencoder": self.autoencoder.to_dict(), "dynamics": asdict(self.dynamics)}

    @classmethod
    def from_dict(cls, d: dict) -> "DynamicsModelConfig":
        return cls(AutoEncoderConfig(**d["autoencoder"]), DynamicsConfig(**_tuples(d["dynamics"])))


class DynamicsModel(nn.Module):
    """P_t --encoder--> z_P;  A_t --Action-MLP--> z_A;  [z_P, z_A] --Global-MLP--> z_Gl
    --decoder--> P_t+1 (thesis 4.3 and A.2.3)."""

    def __init__(self, cfg: DynamicsModelConfig):
        super().__init__()
        self.cfg = cfg
        latent = cfg.autoencoder.latent_size
        self.autoencoder = AutoEncoder(cfg.autoencoder)
        self.action_mlp = mlp(cfg.dynamics.action_size, *cfg.dynamics.action_widths)
        self.global_mlp = mlp(latent + cfg.dynamics.action_widths[-1], *cfg.dynamics.global_widths, latent)

    @property
    def encoder(self):
        return self.autoencoder.encoder

    @property
    def decoder(self):
        return self.autoencoder.decoder

    def neighbourhoods(self, points):
        return self.encoder.neighbourhoods(points)

    def latent_step(self, z, action):
        z_next = self.global_mlp(torch.cat([z, self.action_mlp(action)], -1))
        return z + z_next if self.cfg.dynamics.residual else z_next

    def forward(self, points, action, nbrs=None):
        """-> (predicted latent z_Gl, predicted cloud)."""
        z_next = self.latent_step(self.encoder(points, nbrs), action)
        return z_next, self.decoder(z_next)


def count_parameters(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


# ----------------------------------------------------------------------------- registries
# The CLI takes its choices from these (encoders, decoders, dynamics models, backbones,
# strategies); a new entry here is a new choice there.

STRATEGIES = {
    "A": "encoder, decoder and dynamics MLPs trained from scratch",
    "B": "pre-trained autoencoder frozen; only Action-MLP and Global-MLP train",
    "C": "pre-trained autoencoder fine-tuned together with the dynamics MLPs",
}


DYNAMICS_MODELS = {
    "latent": (DynamicsModelConfig, DynamicsModel),            # the thesis: decode P_t+1 from a latent
    "displacement": (DisplacementConfig, DisplacementModel),  # P_t + Δ(P_t, gripper)
}
__all__ = ["ENCODERS", "DECODERS", "DYNAMICS_MODELS", "BACKBONES", "STRATEGIES"]
