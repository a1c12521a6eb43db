"""LMDriveEncoder: reproduction of LMDrive's vision encoder against the reference set A.

The reference (shared/reference/lmdrive_encoder/set_a) was produced by running the original
code with synthetic weights from a recipe over keys.json; the recipe is rebuilt here.
"""
from __future__ import annotations

import copy
import json
import math
import zlib
from pathlib import Path

import pytest
import torch

from vldrive.checkpoint_lmdrive import (import_lmdrive_encoder, lmdrive_key_list,
                                        load_lmdrive_checkpoint)
from vldrive.config import PRESETS, EncoderConfig, VLDriveConfig
from vldrive.encoder import LMDriveEncoder

REF = Path(__file__).resolve().parents[1] / ".." / "shared" / "reference" / "lmdrive_encoder" / "set_a"
needs_ref = pytest.mark.skipif(not (REF / "keys.json").exists(),
                               reason=f"reference data not found at {REF}")

torch.set_num_threads(2)


# ------------------------------------------------------------------------------------------
# helpers
# ------------------------------------------------------------------------------------------

def recipe_value(name: str, shape, canonical: str, salt: str = "") -> torch.Tensor:
    """The set-A weight recipe for one key (README "Weight recipe")."""
    s = tuple(shape)
    last = name.rsplit(".", 1)[-1]
    g = torch.Generator().manual_seed(zlib.crc32((salt + canonical).encode()))
    if last == "running_var":
        return 0.5 + torch.rand(s, generator=g)
    if last == "running_mean":
        return 0.1 * torch.randn(s, generator=g)
    if last == "num_batches_tracked":
        return torch.zeros(s, dtype=torch.int64)
    if last == "weight" and len(s) == 1:
        return 1.0 + 0.1 * torch.randn(s, generator=g)
    if "bias" in last:
        return 0.02 * torch.randn(s, generator=g)
    fan_in = math.prod(s[1:]) if len(s) > 1 else s[0]
    return torch.randn(s, generator=g) * (1.0 / math.sqrt(fan_in))


def recipe_state_dict(salt: str = "") -> dict[str, torch.Tensor]:
    """All 888 entries of keys.json; a tied key is the *same tensor* as its canonical key."""
    keys = json.loads((REF / "keys.json").read_text())
    aliases = json.loads((REF / "aliases.json").read_text())
    sd: dict[str, torch.Tensor] = {}
    for name, shape, _dtype in keys:
        canonical = aliases.get(name, name)
        sd[name] = sd[canonical] if canonical in sd else recipe_value(name, shape, canonical, salt)
    return sd


def load_reference_inputs() -> dict[str, torch.Tensor]:
    from safetensors.torch import load_file
    inp = load_file(str(REF / "inputs.safetensors"))
    # rgb is stored as float16 but exactly representable: .float() is the fp32 that was fed
    return {k: v.float() if v.dtype == torch.float16 else v for k, v in inp.items()}


def random_inputs(cfg: EncoderConfig, num_points: list[int], seed: int = 0,
                  pad_to: int | None = None) -> dict[str, torch.Tensor]:
    """A batch with ragged LiDAR (some points outside the BEV range, zero padding after)."""
    g = torch.Generator().manual_seed(seed)
    B = len(num_points)
    x = {"rgb_front": torch.randn(B, 3, cfg.front_size, cfg.front_size, generator=g)}
    for v in ("left", "right", "rear", "center"):
        x[f"rgb_{v}"] = torch.randn(B, 3, cfg.side_size, cfg.side_size, generator=g)
    P = pad_to or max(num_points) + 16
    lidar = torch.zeros(B, P, 4)
    (x0, x1), (y0, y1) = cfg.lidar_x_range, cfg.lidar_y_range
    for b, n in enumerate(num_points):
        r = torch.rand(n, 4, generator=g)
        lidar[b, :n, 0] = x0 - 3 + (x1 - x0 + 6) * r[:, 0]     # ~10 % outside the range
        lidar[b, :n, 1] = y0 - 3 + (y1 - y0 + 6) * r[:, 1]
        lidar[b, :n, 2] = -2.5 + 3.5 * r[:, 2]
        lidar[b, :n, 3] = r[:, 3]
    x["lidar"] = lidar
    x["num_points"] = torch.tensor(num_points, dtype=torch.int64).reshape(B, 1)
    x["velocity"] = 10 * torch.rand(B, 1, generator=g)
    x["target_point"] = torch.zeros(B, 2)
    return x


def randomised(cfg: EncoderConfig, seed: int = 0) -> LMDriveEncoder:
    """An eval-mode encoder with non-trivial BN statistics (default init leaves them 0/1)."""
    torch.manual_seed(seed)
    m = LMDriveEncoder(cfg).eval()
    for mod in m.modules():
        if isinstance(mod, (torch.nn.BatchNorm1d, torch.nn.BatchNorm2d)):
            mod.running_mean.normal_(0, 0.1)
            mod.running_var.uniform_(0.5, 1.5)
    return m


# ------------------------------------------------------------------------------------------
# fixtures
# ------------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def recipe_sd():
    return recipe_state_dict()


@pytest.fixture(scope="module")
def ref_model(recipe_sd):
    return import_lmdrive_encoder(recipe_sd)


@pytest.fixture(scope="module")
def ref_io():
    from safetensors.torch import load_file
    return load_reference_inputs(), load_file(str(REF / "outputs.safetensors"))


# ------------------------------------------------------------------------------------------
# reference reproduction
# ------------------------------------------------------------------------------------------

@needs_ref
def test_recipe_matches_weights_check(recipe_sd):
    check = json.loads((REF / "weights_check.json").read_text())
    assert len(recipe_sd) == 888
    for k, c in check.items():
        if k.startswith("__"):
            continue
        t = recipe_sd[k]
        assert list(t.shape) == c["shape"], k
        assert t.flatten()[:5].double().tolist() == pytest.approx(c["first5"], abs=1e-7), k
        assert t.double().sum().item() == pytest.approx(c["sum"], rel=1e-6, abs=1e-6), k
        assert t.double().abs().sum().item() == pytest.approx(c["abs_sum"], rel=1e-6), k
    total = sum(v.double().sum().item() for v in recipe_sd.values() if v.is_floating_point())
    assert total == pytest.approx(check["__all_float_keys_total_sum"], rel=1e-9)
    aliases = json.loads((REF / "aliases.json").read_text())
    assert all(recipe_sd[a] is recipe_sd[c] for a, c in aliases.items())


@needs_ref
def test_key_list_matches_original_layout():
    keys = json.loads((REF / "keys.json").read_text())
    ours = dict(lmdrive_key_list())
    assert len(ours) == len(keys) == 888
    assert ours == {k: tuple(s) for k, s, _ in keys}


@needs_ref
def test_reference_features_fp32(ref_model, ref_io):
    x, out = ref_io
    with torch.no_grad():
        ref_model(x)                        # warm-up (first-forward sin glitch of the build)
        feats, cap = ref_model.forward_with_intermediates(x)
    assert feats.shape == (1, 106, 256) and feats.dtype == torch.float32
    diff = (feats - out["features"]).abs()
    assert diff.max().item() <= 5e-5, f"features max abs diff {diff.max().item():.3g}"
    assert (feats - out["features_fp64"]).abs().max().item() <= 5e-5
    for name, ours in (("encoder_in", cap["encoder_in"]), ("encoder_out", cap["encoder_out"]),
                       ("front_patch_embed", cap["patch_embed_front"])):
        assert ours.shape == out[name].shape, name
        assert (ours - out[name]).abs().max().item() <= 5e-5, name
    stats = json.loads((REF / "stats.json").read_text())
    assert cap["num_points_in_range"] == stats["lidar_points_in_range"] == 30000
    assert cap["num_pillars"] == stats["lidar_unique_pillars"] == 23337
    canvas = cap["pillar_canvas"]
    assert int((canvas.abs().sum(1) > 0).sum()) == stats["pillar_canvas"]["nonzero_cells"]
    assert canvas.double().sum().item() == pytest.approx(stats["pillar_canvas"]["sum"], rel=1e-6)
    from safetensors.torch import load_file
    bev16 = load_file(str(REF / "intermediate_lidar_bev_f16.safetensors"))["lidar_bev"]
    assert (cap["lidar_bev"] - bev16.float()).abs().max().item() < 4e-3   # fp16 rounding


@needs_ref
def test_reference_batched_with_a_ragged_sample(ref_model, ref_io):
    # B=2: the reference frame beside a frame with far fewer points (its rows past num_points
    # hold junk that must be ignored); sample 0 must still reproduce the reference.
    x, out = ref_io
    other = random_inputs(EncoderConfig(), [5000], seed=5, pad_to=x["lidar"].shape[1])
    other["lidar"][:, 5000:] = 7.0                         # junk inside the BEV range
    xb = {k: torch.cat([x[k], other[k]]) for k in x}
    with torch.no_grad():
        y = ref_model(xb)
        alone = ref_model({k: v[:, :5000] if k == "lidar" else v for k, v in other.items()})
    assert y.shape == (2, 106, 256)
    assert (y[:1] - out["features"]).abs().max().item() <= 5e-5
    assert (y[1:] - alone).abs().max().item() <= 1e-5


@needs_ref
def test_reference_features_bf16(ref_model, ref_io):
    x, out = ref_io
    m = copy.deepcopy(ref_model).to(torch.bfloat16)
    with torch.no_grad():
        feats = m(x)                       # fp32 inputs are cast inside
    assert feats.dtype == torch.bfloat16 and feats.shape == (1, 106, 256)
    d = (feats.float() - out["features_fp64"]).abs()
    assert torch.isfinite(d).all()
    assert d.max().item() < 0.15 and d.mean().item() < 0.02, (d.max().item(), d.mean().item())


# ------------------------------------------------------------------------------------------
# import errors
# ------------------------------------------------------------------------------------------

@needs_ref
@pytest.mark.parametrize("case", ["missing", "missing_tied", "missing_unused", "extra",
                                  "shape", "tied_mismatch", "not_tensor"])
def test_import_errors(recipe_sd, case):
    sd = dict(recipe_sd)
    if case == "missing":
        key = "decoder.layers.1.norm2.bias"
        del sd[key]
    elif case == "missing_tied":
        key = "rgb_patch_embed.backbone.layer3.2.bn2.running_var"
        del sd[key]
    elif case == "missing_unused":
        key = "traffic_pred_head.2.weight"
        del sd[key]
    elif case == "extra":
        key = "decoder.layers.3.norm1.weight"
        sd[key] = torch.ones(256)
    elif case == "shape":
        key = "lidar_backbone.reduce_size.weight"
        sd[key] = torch.zeros(256, 192, 3, 3)
    elif case == "tied_mismatch":
        key = "rgb_patch_embed.backbone.layer2.0.conv2.weight"
        sd[key] = sd[key].clone()
        sd[key][0, 0, 0, 0] += 1e-3
    else:
        key = "velocity_fc.bias"
        sd[key] = [0.0] * 256
    with pytest.raises(ValueError) as e:
        import_lmdrive_encoder(sd)
    assert key in str(e.value)
    if case == "shape":
        assert "(256, 192, 2, 2)" in str(e.value) and "(256, 192, 3, 3)" in str(e.value)


@needs_ref
def test_import_drops_unused_and_tied(ref_model, recipe_sd):
    own = ref_model.state_dict()
    assert len(own) == 888 - 330 - 16
    assert not any(k.startswith(("rgb_patch_embed.backbone.", "waypoints_generator.",
                                 "traffic_light_pred_head.", "stop_sign_head.",
                                 "traffic_pred_head.")) for k in own)
    assert all(torch.equal(v, recipe_sd[k]) for k, v in own.items())
    assert not ref_model.training


# ------------------------------------------------------------------------------------------
# checkpoint files
# ------------------------------------------------------------------------------------------

def _original_layout_random(cfg: EncoderConfig) -> dict[str, torch.Tensor]:
    """A random state dict in the original's layout for ``cfg`` (tied keys share tensors)."""
    g = torch.Generator().manual_seed(7)
    sd: dict[str, torch.Tensor] = {}
    for k, shape in lmdrive_key_list(cfg):
        canonical = k.replace("rgb_patch_embed.backbone.", "rgb_backbone.")
        if canonical in sd:
            sd[k] = sd[canonical]
        elif k.endswith("num_batches_tracked"):
            sd[k] = torch.zeros(shape, dtype=torch.int64)
        elif k.endswith("running_var"):
            sd[k] = 0.5 + torch.rand(shape, generator=g)
        else:
            sd[k] = 0.1 * torch.randn(shape, generator=g)
    return sd


def _same_weights(model: LMDriveEncoder, sd) -> bool:
    return all(torch.equal(v, sd[k]) for k, v in model.state_dict().items())


def test_checkpoint_pt_round_trip(tmp_path):
    cfg = VLDriveConfig.from_name("vldrive-tiny").encoder
    sd = _original_layout_random(cfg)
    plain = tmp_path / "enc.pt"
    torch.save(sd, plain)
    assert _same_weights(load_lmdrive_checkpoint(plain, cfg), sd)
    # LMDrive's full checkpoints nest the encoder under visual_encoder. (and other modules
    # beside it, which are ignored)
    nested = tmp_path / "full.pth"
    torch.save({"state_dict": {**{"visual_encoder." + k: v for k, v in sd.items()},
                               "ln_vision.weight": torch.ones(cfg.d_model)},
                "epoch": 3}, nested)
    assert _same_weights(load_lmdrive_checkpoint(nested, cfg), sd)
    wrapped = tmp_path / "m.ckpt"
    torch.save({"model": {"visual_encoder." + k: v for k, v in sd.items()}}, wrapped)
    assert _same_weights(load_lmdrive_checkpoint(wrapped, cfg), sd)


def test_checkpoint_safetensors_and_refusals(tmp_path):
    from safetensors.torch import save_file
    cfg = VLDriveConfig.from_name("vldrive-tiny").encoder
    sd = _original_layout_random(cfg)
    # safetensors cannot hold one tensor twice: a file with only the rgb_backbone copy loads
    st = tmp_path / "enc.safetensors"
    save_file({k: v for k, v in sd.items() if not k.startswith("rgb_patch_embed.backbone.")}, st)
    assert _same_weights(load_lmdrive_checkpoint(st, cfg), sd)
    # weights_only=True: a pickled arbitrary object is refused, not executed
    bad = tmp_path / "bad.pt"
    torch.save({"state_dict": sd, "cfg": EncoderConfig()}, bad)
    with pytest.raises(ValueError, match="weights_only"):
        load_lmdrive_checkpoint(bad, cfg)
    with pytest.raises(ValueError, match="extension"):
        load_lmdrive_checkpoint(tmp_path / "enc.npz", cfg)


# ------------------------------------------------------------------------------------------
# presets, batching, dtypes
# ------------------------------------------------------------------------------------------

@pytest.mark.parametrize("name", sorted(PRESETS))
def test_presets_build(name):
    cfg = VLDriveConfig.from_name(name).encoder
    with torch.device("meta"):
        m = LMDriveEncoder(cfg)
    assert m.n_tokens == cfg.n_tokens
    if name in ("vldrive-llama-star", "vldrive-tinyllama"):
        assert cfg == EncoderConfig()           # LMDrive's sizes: the reference model
        n = sum(p.numel() for p in m.parameters())
        # README: 31,318,862 unique parameters, 31,236,672 of them used by this forward
        # (the difference, 82,190, is the four unused heads, which the importer drops)
        assert n == 31_236_672


@pytest.mark.parametrize("name", ["vldrive-tiny", "vldrive-small"])
def test_small_presets_batched_equals_alone(name):
    cfg = VLDriveConfig.from_name(name).encoder
    m = randomised(cfg)
    nps = [700, 0, 2500]
    x = random_inputs(cfg, nps)
    with torch.no_grad():
        y = m(x)
        assert y.shape == (3, cfg.n_tokens, cfg.d_model) and torch.isfinite(y).all()
        for b, n in enumerate(nps):
            # alone, with the padding cut to its own num_points (so padding must be ignored)
            xb = {k: v[b:b + 1] for k, v in x.items()}
            xb["lidar"] = xb["lidar"][:, :max(n, 1)]
            del xb["target_point"]                  # optional, unused
            yb = m(xb)
            assert (y[b:b + 1] - yb).abs().max().item() <= 1e-5, b
        # the LiDAR matters: more points change the output
        x2 = dict(x, num_points=torch.tensor([[700], [300], [2500]]))
        assert (m(x2)[1] - y[1]).abs().max().item() > 1e-6


@pytest.mark.parametrize("name", ["vldrive-tiny", "vldrive-small"])
def test_small_presets_bf16_close_to_fp32(name):
    cfg = VLDriveConfig.from_name(name).encoder
    m = randomised(cfg, seed=1)
    x = random_inputs(cfg, [1500, 40], seed=3)
    with torch.no_grad():
        y = m(x)
        yb = m.to(torch.bfloat16)(x)
    assert yb.dtype == torch.bfloat16
    d = (yb.float() - y).abs()
    assert d.max().item() < 0.2 and d.mean().item() < 0.02, (d.max().item(), d.mean().item())


def test_pillar_edges_and_empty_lidar():
    cfg = VLDriveConfig.from_name("vldrive-tiny").encoder
    m = randomised(cfg, seed=2)
    pp = m.lidar_backbone.point_pillar_net
    G = cfg.grid_size
    (x0, x1), (y0, y1) = cfg.lidar_x_range, cfg.lidar_y_range
    # one point per corner region, plus out-of-range and padding rows
    pts = torch.tensor([[[x1 - 0.01, y0 + 0.01, 0.0, 1.0],   # far +x, min y → row 0, col 0
                         [x0, y1 - 0.01, 0.0, 1.0],          # min x, max y → row G-1, col G-1
                         [x1, 0.0, 0.0, 1.0],                # x == max: out of range
                         [0.0, y0 - 0.1, 0.0, 1.0],          # y < min: out of range
                         [0.0, 0.0, 0.0, 0.0]]])             # padding (num_points = 4)
    with torch.no_grad():
        canvas = pp(pts, torch.tensor([[4]]), torch.float32)
    assert canvas.shape == (1, cfg.pillar_channels, G, G)
    occupied = (canvas.abs().sum(1)[0] > 0).nonzero().tolist()
    assert occupied == [[0, 0], [G - 1, G - 1]]
    # no point at all: the canvas is empty and the forward still runs
    x = random_inputs(cfg, [0, 0])
    with torch.no_grad():
        assert torch.isfinite(m(x)).all()
