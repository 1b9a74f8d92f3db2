"""doughtrain.models: shapes, thesis sizes, and reuse of cached neighbourhoods."""

import math

import pytest
import torch

from doughtrain import ops
from doughtrain.data import make_transforms, transform_points
from doughtrain.models import (AutoEncoder, AutoEncoderConfig, DynamicsConfig, DynamicsModel, DynamicsModelConfig,
                               FoldingDecoderConfig, MLPDecoderConfig, PointNet2Config, PointNetConfig,
                               PointTransformerConfig, SetAbstraction, autoencoder_config)

TINY = {
    "pointnet": PointNetConfig(latent_size=16, widths=(8, 16)),
    "pointnet2": PointNet2Config(latent_size=16, stages=(SetAbstraction(0.5, 0.3, (8, 8)), SetAbstraction(0.25, 0.6, (16,))),
                                 global_widths=(16,), max_neighbours=8),
    "point-transformer": PointTransformerConfig(latent_size=16, dims=(8, 16), down_k=(8, 8), block_k=6, hidden=8),
}


def _points(B=2, N=64, seed=0):
    g = torch.Generator().manual_seed(seed)
    p = torch.randn(B, N, 3, generator=g, dtype=torch.float64)
    return p / p.norm(dim=-1).max()


@pytest.mark.parametrize("encoder", list(TINY))
def test_encoder_shape_and_cached_neighbourhoods_reused_across_augmentation(encoder):
    torch.manual_seed(0)
    cfg = AutoEncoderConfig(encoder, "mlp", TINY[encoder], MLPDecoderConfig(16, 64, (16,)))
    model = AutoEncoder(cfg).double()
    pts = _points()
    nbrs = model.neighbourhoods(pts)
    z = model.encoder(pts)
    assert z.shape == (2, 16)
    assert torch.allclose(model.encoder(pts, nbrs), z)
    T, _ = make_transforms(torch.tensor([6 * 11 * math.pi / 180, 6 * 40 * math.pi / 180]), torch.tensor([True, False]))
    moved = transform_points(pts, T.double())
    # indices of the original cloud are valid for its rotated / mirrored copy
    assert torch.allclose(model.encoder(moved, nbrs), model.encoder(moved), atol=1e-12)
    assert model(pts).shape == (2, 64, 3)


@pytest.mark.parametrize("shape", ["ball", "sphere"])
def test_folding_decoder(shape):
    dec = AutoEncoder(AutoEncoderConfig("pointnet", "folding", TINY["pointnet"],
                                        FoldingDecoderConfig(16, 50, 8, shape))).decoder
    r = dec.seeds.norm(dim=-1)
    assert dec.seeds.shape == (50, 3) and r.max() <= 1 + 1e-6
    if shape == "sphere":
        assert torch.allclose(r, torch.ones(50), atol=1e-5)
    assert dec(torch.randn(3, 16)).shape == (3, 50, 3)


def test_thesis_default_sizes():
    cfg = autoencoder_config("point-transformer", "mlp")
    dec = [m for m in AutoEncoder(cfg).decoder.net if isinstance(m, torch.nn.Linear)]
    assert [(m.in_features, m.out_features) for m in dec] == [(256, 256), (256, 512), (512, 1024), (1024, 3072)]
    assert cfg.encoder_config.down_k == (16, 16, 32, 64) and cfg.encoder_config.dims == (32, 64, 128, 256)
    n, counts = 1024, []
    for _ in cfg.encoder_config.down_k:
        n = ops.n_sampled(n, 0.25)
        counts.append(n)
    assert counts == [256, 64, 16, 4]
    pn2 = PointNet2Config()
    assert [(s.ratio, s.radius) for s in pn2.stages] == [(0.5, 0.1), (0.4, 0.2), (0.1, 0.4)]
    dyn = DynamicsModel(DynamicsModelConfig(autoencoder_config("pointnet")))
    sizes = lambda seq: [(m.in_features, m.out_features) for m in seq if isinstance(m, torch.nn.Linear)]  # noqa: E731
    assert sizes(dyn.action_mlp) == [(11, 32), (32, 32)]
    assert sizes(dyn.global_mlp) == [(288, 64), (64, 128), (128, 256)]


def test_dynamics_forward_and_residual():
    cfg = AutoEncoderConfig("pointnet", "mlp", TINY["pointnet"], MLPDecoderConfig(16, 64, (16,)))
    for residual in (False, True):
        m = DynamicsModel(DynamicsModelConfig(cfg, DynamicsConfig(residual=residual)))
        z, p = m(_points().float(), torch.randn(2, 11))
        assert z.shape == (2, 16) and p.shape == (2, 64, 3)
    with torch.no_grad():
        for layer in m.global_mlp:
            if isinstance(layer, torch.nn.Linear):
                layer.weight.zero_()
                layer.bias.zero_()
    z0 = m.encoder(_points().float())
    assert torch.equal(m.latent_step(z0, torch.randn(2, 11)), z0)   # residual: zero MLP = no change
