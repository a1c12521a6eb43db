"""bf16 inference is selectable and stays close to fp32."""
import torch

from vldrive.checkpoint import load_checkpoint, save_checkpoint
from vldrive.config import VLDriveConfig
from vldrive.model import VLDrive
from vldrive.synthetic import synthetic_sensors
from vldrive.tokenizer import default_tokenizer


def test_bf16_waypoints_close_to_fp32(tmp_path):
    torch.manual_seed(0)
    cfg = VLDriveConfig.from_name("vldrive-tiny")
    ref = VLDrive(cfg).eval()
    tok = default_tokenizer()
    save_checkpoint(ref, tmp_path / "ck", tok)
    m32, _ = load_checkpoint(tmp_path / "ck", dtype="fp32")
    m16, _ = load_checkpoint(tmp_path / "ck", dtype="bf16")
    assert m16.dtype == torch.bfloat16 and m16.lm.layers[0].mlp.up_proj.weight.dtype == torch.bfloat16
    ids = tok.encode("Turn right at the next intersection.")
    states = []
    for m in (m32, m16):
        s = m.new_state()
        m.set_instruction(s, ids)
        states.append(s)
    g = torch.Generator().manual_seed(0)
    diffs, scale = [], []
    for t in range(10):
        x = synthetic_sensors(cfg.encoder, 1, generator=g, speed=3.0, points=2000)
        with torch.no_grad():
            f32 = m32.encode(x)
            f16 = m16.encode(x)
            r32 = m32.step([states[0]], f32, clear_on_end=False)[0]
            r16 = m16.step([states[1]], f16, clear_on_end=False)[0]
        assert r16.waypoints.dtype == torch.float32      # results are handed out in fp32
        diffs.append((r32.waypoints - r16.waypoints).abs().max().item())
        scale.append(r32.waypoints.abs().max().item())
    # bf16 has an 8-bit mantissa: a few per cent of the waypoint scale, never more
    assert max(diffs) <= 0.05 * max(scale) + 1e-3, (diffs, scale)
    assert max(diffs) > 0          # it really ran in a different precision
