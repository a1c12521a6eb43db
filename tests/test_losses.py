"""The joint loss, and gradients reaching the pruning scorer through the mask."""
import torch

from vldrive.config import VLDriveConfig
from vldrive.losses import vldrive_loss
from vldrive.model import VLDrive


def _setup(with_rec=True):
    torch.manual_seed(0)
    cfg = VLDriveConfig.from_name("vldrive-tiny")
    m = VLDrive(cfg, with_reconstruction=with_rec).train()
    e = cfg.encoder
    feats = torch.randn(2, 6, e.n_tokens, e.d_model)
    wp = torch.randn(2, 6, 5, 2)
    end = torch.zeros(2, 6, dtype=torch.long)
    end[:, -1] = 1
    texts = [[(0, [1, 2, 3])], [(0, [4, 5]), (3, [6])]]
    return cfg, m, feats, wp, end, texts


def test_loss_terms_match_formulas():
    cfg, m, feats, wp, end, texts = _setup()
    out = m.forward_clip(feats, texts)
    terms = vldrive_loss(out, wp, end, cfg)
    l1 = (out.waypoints - wp).abs().mean()
    ce = torch.nn.functional.cross_entropy(out.end_logits.reshape(-1, 2), end.reshape(-1))
    prun = ((0.3 - out.keep.mean(-1)) ** 2).mean()
    rec = ((1 - out.keep) * (out.feats - out.reconstruction).pow(2).mean(-1)).mean()
    assert torch.allclose(terms.waypoint, l1, atol=1e-6)
    assert torch.allclose(terms.end, ce, atol=1e-6)
    assert torch.allclose(terms.prun, prun, atol=1e-6)
    assert torch.allclose(terms.rec, rec, atol=1e-6)
    assert torch.allclose(terms.total, l1 + 0.2 * ce + 10 * prun + 1 * rec, atol=1e-5)
    # the training mask is hard 0/1 in value
    assert set(out.keep.detach().unique().tolist()) <= {0.0, 1.0}


def test_end_flag_class_weighting_is_weighted_ce():
    # the positive class weighted: equals cross_entropy's own class weights (weighted mean)
    import dataclasses
    cfg, m, feats, wp, end, texts = _setup()
    out = m.forward_clip(feats, texts)
    w = 25.0
    cfg_w = dataclasses.replace(cfg, loss=dataclasses.replace(cfg.loss, end_pos_weight=w))
    got = vldrive_loss(out, wp, end, cfg_w).end
    want = torch.nn.functional.cross_entropy(out.end_logits.reshape(-1, 2), end.reshape(-1),
                                             weight=torch.tensor([1.0, w]))
    assert torch.allclose(got, want, atol=1e-6)
    plain = vldrive_loss(out, wp, end, cfg).end
    assert not torch.allclose(got, plain)        # 1/6 positives: the weighting shows
    # the positives' share of the gradient grows with the weight
    logits = out.end_logits.detach().clone().requires_grad_(True)
    pos = end.bool()

    def pos_share(c):
        g, = torch.autograd.grad(vldrive_loss(dataclasses.replace(out, end_logits=logits), wp,
                                              end, c).end, logits)
        return float(g[pos].abs().sum() / g.abs().sum())
    assert pos_share(cfg_w) > pos_share(cfg) + 0.3


def _scorer_grad(m):
    return sum(p.grad.abs().sum() for p in m.scorer.parameters() if p.grad is not None)


def test_gradient_reaches_scorer_through_main_path_mask():
    """Waypoint loss alone (no prun/rec terms) still trains the scorer: the straight-through
    mask multiplies the kept queries."""
    cfg, m, feats, wp, end, texts = _setup(with_rec=False)
    out = m.forward_clip(feats, texts)
    (out.waypoints - wp).abs().mean().backward()
    assert _scorer_grad(m) > 0


def test_gradient_reaches_scorer_through_reconstruction():
    cfg, m, feats, wp, end, texts = _setup()
    out = m.forward_clip(feats, texts)
    terms = vldrive_loss(out, wp, end, cfg)
    terms.rec.backward()
    assert _scorer_grad(m) > 0
    assert m.reconstructor.mask_embed.grad.abs().sum() > 0
    # and the pruning-ratio term alone reaches it too
    m.zero_grad()
    out = m.forward_clip(feats, texts)
    vldrive_loss(out, wp, end, cfg).prun.backward()
    assert _scorer_grad(m) > 0


def test_gumbel_mask_is_stochastic_in_training_deterministic_in_eval():
    cfg, m, feats, wp, end, texts = _setup()
    a = m.forward_clip(feats, texts).keep
    b = m.forward_clip(feats, texts).keep
    assert not torch.equal(a, b)
    m.eval()
    with torch.no_grad():
        c = m.forward_clip(feats, texts).keep
        d = m.forward_clip(feats, texts).keep
    assert torch.equal(c, d)
    assert (c.sum(-1) >= cfg.pruning.min_keep).all()


def test_frame_weighted_waypoint_loss_is_the_weighted_mean_of_the_frames_l1():
    cfg, m, feats, wp, end, texts = _setup()
    out = m.forward_clip(feats, texts)
    per_frame = (out.waypoints - wp).abs().mean((-1, -2))                 # (B, T)
    w = torch.tensor([[1.0, 1.0, 5.0, 1.0, 3.0, 1.0], [1.0, 2.0, 1.0, 1.0, 1.0, 7.0]])
    got = vldrive_loss(out, wp, end, cfg, frame_weight=w).waypoint
    assert torch.allclose(got, (per_frame * w).sum() / w.sum(), atol=1e-6)
    ones = vldrive_loss(out, wp, end, cfg, frame_weight=torch.ones(2, 6)).waypoint
    assert torch.allclose(ones, vldrive_loss(out, wp, end, cfg).waypoint, atol=1e-7)
    assert not torch.allclose(got, ones)
    # padding frames (frame_valid False) carry no weight whatever the weight says
    fv = torch.ones(2, 6, dtype=torch.bool)
    fv[1, :2] = False
    got = vldrive_loss(out, wp, end, cfg, frame_valid=fv, frame_weight=w).waypoint
    wf = w * fv
    assert torch.allclose(got, (per_frame * wf).sum() / wf.sum(), atol=1e-6)
