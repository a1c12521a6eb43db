"""The training fast paths equal the reference: fused DDIA attention and the connector run on
LM frames only give the reference forward_clip's outputs on left-padded, ragged clips."""
from __future__ import annotations

import pytest
import torch

from vldrive.config import VLDriveConfig
from vldrive.losses import vldrive_loss
from vldrive.model import VLDrive


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(0)
    return VLDrive(VLDriveConfig.from_name("vldrive-tiny"), with_reconstruction=True).eval()


def _clips(model, B=3, T=14, seed=0):
    g = torch.Generator().manual_seed(seed)
    e = model.cfg.encoder
    feats = torch.randn(B, T, e.n_tokens, e.d_model, generator=g)
    lens = [T, 9, 5]
    valid = torch.stack([torch.arange(T) >= T - n for n in lens])            # left padding
    lm = torch.stack([((T - 1 - torch.arange(T)) % 2) == 0 for _ in lens]) & valid
    texts = [[(0, [5, 6, 7, 8])], [(T - 9, [9, 10]), (T - 4, [11, 12, 13])],
             [(T - 5, [14, 15, 16])]]
    return feats, texts, lm, valid


@pytest.mark.parametrize("attention", ["ddia", "causal"])
@pytest.mark.parametrize("window", [40, 3])
def test_fused_lm_only_equals_reference(model, attention, window):
    model.cfg.lm.attention = attention
    try:
        feats, texts, lm, valid = _clips(model)
        with torch.no_grad():
            ref = model.forward_clip(feats, texts, lm_frames=lm, frame_valid=valid,
                                     window=window, sample=False)
            fast = model.forward_clip(feats, texts, lm_frames=lm, frame_valid=valid,
                                      window=window, sample=False, lm_only=True, fused=True)
    finally:
        model.cfg.lm.attention = "ddia"
    sup = ref.lm_frames
    torch.testing.assert_close(fast.waypoints[sup], ref.waypoints[sup], atol=1e-5, rtol=1e-4)
    torch.testing.assert_close(fast.end_logits[sup], ref.end_logits[sup], atol=1e-5, rtol=1e-4)
    assert torch.equal(fast.connected, sup)
    assert torch.equal(fast.keep[sup], ref.keep[sup])
    assert fast.keep[~sup].sum() == 0


def test_lm_only_connector_losses_and_gradients(model):
    feats, texts, lm, valid = _clips(model, seed=1)
    model.train()
    try:
        torch.manual_seed(3)
        out = model.forward_clip(feats, texts, lm_frames=lm, frame_valid=valid, lm_only=True,
                                 fused=True)
        wp = torch.randn(out.waypoints.shape)
        end = torch.zeros(lm.shape, dtype=torch.long)
        terms = vldrive_loss(out, wp, end, model.cfg, frame_valid=valid)
        terms.total.backward()
    finally:
        model.eval()
        model.zero_grad(set_to_none=True)
    # the pruning term averages the kept ratio over connected frames only
    conn = out.connected
    expect = ((model.cfg.pruning.keep_ratio - out.keep.float().mean(-1)) ** 2)[conn].mean()
    torch.testing.assert_close(terms.prun, expect)
    assert terms.rec > 0
