"""The encoder's inference fast path (vldrive.fast_encoder) equals the eager encoder."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from vldrive import pillars_kernel
from vldrive.config import EncoderConfig, VLDriveConfig
from vldrive.encoder import LMDriveEncoder
from vldrive.fast_encoder import FastPillars, build_fast_encoder, fold_conv_bn
from vldrive.model import VLDrive
from vldrive.synthetic import synthetic_sensors


def _randomise_bn(module: torch.nn.Module, g: torch.Generator) -> None:
    """Non-trivial BatchNorm statistics, so folding them is really exercised."""
    for m in module.modules():
        if isinstance(m, (torch.nn.BatchNorm1d, torch.nn.BatchNorm2d)):
            n = m.num_features
            m.running_mean.copy_(torch.randn(n, generator=g) * 0.1)
            m.running_var.copy_(torch.rand(n, generator=g) + 0.5)
            m.weight.data.copy_(torch.rand(n, generator=g) + 0.5)
            m.bias.data.copy_(torch.randn(n, generator=g) * 0.1)


def _encoder(cfg: EncoderConfig) -> LMDriveEncoder:
    g = torch.Generator().manual_seed(0)
    torch.manual_seed(0)
    enc = LMDriveEncoder(cfg)
    with torch.no_grad():
        _randomise_bn(enc, g)
    return enc.eval()


def _boundary_lidar(cfg: EncoderConfig, B: int, P: int, g: torch.Generator) -> dict:
    """Points everywhere in range, plus points whose float32 bucketing rounds to index G (the
    clamped last row / column) next to points of the last regular row / column."""
    x = synthetic_sensors(cfg, B, generator=g, speed=2.0, points=P)
    x0, x1 = cfg.lidar_x_range
    y0, y1 = cfg.lidar_y_range
    near_x = float(np.nextafter(np.float32(x1), np.float32(x0)))
    near_y = float(np.nextafter(np.float32(y1), np.float32(y0)))
    edge = torch.tensor([[near_x, near_y, 0.3, 0.5], [near_x, 0.0, -0.2, 0.1],
                         [0.0, near_y, 0.1, 0.9], [x1 - 0.2, y1 - 0.2, 0.4, 0.2],
                         [x1 - 0.1, 0.0, 0.0, 0.3], [0.0, y1 - 0.1, -1.0, 0.7]])
    x["lidar"][:, :edge.shape[0]] = edge
    # ragged clouds: the second sample uses only part of its rows
    if B > 1:
        x["num_points"][1] = P // 2
        x["lidar"][1, P // 2:] = 0
    return x


@pytest.mark.parametrize("impl", ["torch", "kernel"])
@pytest.mark.parametrize("x_range,y_range", [((-25.0, 35.0), (-30.0, 30.0)),
                                              ((-30.0, 30.0), (-25.0, 35.0))])
def test_pillars_exact_including_clamped_edges(x_range, y_range, impl):
    if impl == "kernel" and not pillars_kernel.AVAILABLE:
        pytest.skip("numba is not installed")
    cfg = VLDriveConfig.from_name("vldrive-tiny").encoder
    cfg = EncoderConfig(**{**cfg.__dict__, "lidar_x_range": x_range, "lidar_y_range": y_range})
    enc = _encoder(cfg)
    x = _boundary_lidar(cfg, 3, 3000, torch.Generator().manual_seed(1))
    ref_net = enc.lidar_backbone.point_pillar_net
    fast = FastPillars(ref_net).eval()
    fast.use_kernel = impl == "kernel"
    with torch.inference_mode():
        ref = ref_net(x["lidar"], x["num_points"], torch.float32)
        out = fast(x["lidar"], x["num_points"], torch.float32)
    assert out.shape == ref.shape
    # the rounding that puts a point at index G must really have happened in this test
    G = cfg.grid_size
    p = x["lidar"][0, :3].float()
    mins = torch.tensor([cfg.lidar_x_range[0], cfg.lidar_y_range[0]])
    idx = ((p[:, :2] - mins) * cfg.pixels_per_meter).long()
    assert (idx == G).any()
    torch.testing.assert_close(out, ref, rtol=0, atol=1e-5)


@pytest.mark.parametrize("packed", [True, False])
@pytest.mark.parametrize("preset", ["vldrive-tiny", "vldrive-mini"])
def test_fast_encoder_equals_eager(preset, packed, monkeypatch):
    import vldrive.fast_encoder as fe
    if not packed:              # the plain-conv fallback where oneDNN's fused ops are absent
        monkeypatch.setattr(fe, "_MKLDNN", False)
    cfg = VLDriveConfig.from_name(preset).encoder
    enc = _encoder(cfg)
    fast = build_fast_encoder(enc)
    x = _boundary_lidar(cfg, 2, 4000, torch.Generator().manual_seed(2))
    with torch.inference_mode():
        ref = enc(x)
        out = fast(x)
    assert out.shape == ref.shape
    assert (out - ref).abs().max().item() <= 1e-4 * max(1.0, ref.abs().max().item())


@pytest.mark.parametrize("packed", [True, False])
def test_fast_encoder_bf16_within_bf16_tolerance(packed, monkeypatch):
    import vldrive.fast_encoder as fe
    if packed and not fe.packed_path(torch.bfloat16):
        pytest.skip("this CPU has no bf16 arithmetic: oneDNN refuses bf16 convolutions here")
    if not packed:              # the plain-conv path CPUs without bf16 arithmetic take
        monkeypatch.setattr(fe, "native_bf16", lambda: False)
        assert not fe.packed_path(torch.bfloat16)
    cfg = VLDriveConfig.from_name("vldrive-mini").encoder
    enc = _encoder(cfg)
    x = synthetic_sensors(cfg, 2, generator=torch.Generator().manual_seed(3), points=3000)
    with torch.inference_mode():
        ref = enc(x).float()
        enc16 = enc.to(torch.bfloat16)
        fast = build_fast_encoder(enc16)
        eager16 = enc16(x).float()
        out = fast(x).float()
    # the fast bf16 path is no further from fp32 than the eager bf16 path, give or take
    err_fast = (out - ref).abs().mean().item()
    err_eager = (eager16 - ref).abs().mean().item()
    assert err_fast <= 1.5 * err_eager + 1e-3, (err_fast, err_eager)


def test_fold_conv_bn_matches_conv_then_bn():
    g = torch.Generator().manual_seed(4)
    conv = torch.nn.Conv2d(5, 7, 3, stride=2, padding=1, bias=False)
    bn = torch.nn.BatchNorm2d(7)
    with torch.no_grad():
        _randomise_bn(bn, g)
    bn.eval()
    x = torch.randn(2, 5, 11, 13, generator=g)
    with torch.no_grad():
        torch.testing.assert_close(fold_conv_bn(conv, bn)(x), bn(conv(x)), rtol=1e-5, atol=1e-5)


def test_model_fast_path_is_inference_only_and_outside_the_state_dict():
    torch.manual_seed(0)
    m = VLDrive(VLDriveConfig.from_name("vldrive-tiny")).eval()
    keys = set(m.state_dict())
    m.use_fast_encoder()
    assert set(m.state_dict()) == keys
    x = synthetic_sensors(m.cfg.encoder, 1, points=500)
    with torch.inference_mode():
        fast = m.encode(x)
        m.use_fast_encoder(False)
        eager = m.encode(x)
    torch.testing.assert_close(fast, eager, rtol=1e-4, atol=1e-4)
    m.use_fast_encoder()
    m.train()        # training always runs the eager encoder (the fast one holds copies)
    assert m.__dict__["_fast_encoder"] is not None
    with pytest.raises(ValueError, match="encoder: the fast path is for inference"):
        build_fast_encoder(m.encoder.train())


def test_building_the_fast_path_leaves_the_global_rng_alone():
    # its folded layers are fresh nn.Conv2d / nn.Linear modules (random init, then overwritten);
    # a training run that builds one for its feature cache must draw the batches of one that
    # found the cache built
    enc = _encoder(VLDriveConfig.from_name("vldrive-tiny").encoder)
    torch.manual_seed(7)
    before = torch.get_rng_state()
    build_fast_encoder(enc)
    assert torch.equal(torch.get_rng_state(), before)
