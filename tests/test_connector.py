"""CCDP keep rule, packing, and MEFA's memory-bank rule."""
import torch

from vldrive.config import VLDriveConfig
from vldrive.mefa import MEFA, clip_memory_average, memory_average
from vldrive.pruning import keep_mask, pack_kept


def _lp(keep_logits):
    t = torch.tensor(keep_logits, dtype=torch.float32)
    return torch.log_softmax(torch.stack([torch.zeros_like(t), t], -1), -1)


def test_inference_keep_rule_and_min_keep():
    lp = _lp([[2.0, -1.0, 0.5, -3.0, 0.0, 1.0], [-1.0, -2.0, -0.5, -3.0, -4.0, -0.1]])
    m = keep_mask(lp, min_keep=2)
    # row 0: P(keep) > P(drop) where logit > 0 (0.0 is a tie: dropped)
    assert m[0].tolist() == [1, 0, 1, 0, 0, 1]
    # row 1: nothing passes, so the two highest-scoring tokens are kept
    assert m[1].tolist() == [0, 0, 1, 0, 0, 1]
    idx, valid, counts = pack_kept(m)
    assert counts == [3, 2]
    assert idx[0].tolist() == [0, 2, 5] and idx[1, :2].tolist() == [2, 5]
    assert valid.tolist() == [[True, True, True], [True, True, False]]


def test_training_mask_hard_with_straight_through_grad():
    logits = torch.randn(4, 30, requires_grad=True)
    lp = torch.log_softmax(torch.stack([torch.zeros_like(logits), logits], -1), -1)
    torch.manual_seed(0)
    m = keep_mask(lp, min_keep=5, sample=True)
    assert set(m.detach().unique().tolist()) <= {0.0, 1.0}
    assert (m.detach().sum(-1) >= 5).all()
    (m * torch.arange(30.0)).sum().backward()
    assert logits.grad.abs().sum() > 0


def test_memory_rule_matches_explicit_bank():
    z = 3
    feats = torch.randn(2, 7, 5, 4)
    got = clip_memory_average(feats, z)
    for b in range(2):
        for t in range(7):
            hist = feats[b, max(0, t - z):t]
            want = memory_average(hist if t else None, feats[b, t])
            assert torch.allclose(got[b, t], want, atol=1e-6)
    # first frame: the bank is empty, B_avg is the frame itself
    assert torch.equal(got[:, 0], feats[:, 0])


def test_qformer_outputs_one_token_per_kept_query_and_ignores_padding():
    cfg = VLDriveConfig.from_name("vldrive-tiny")
    e = cfg.encoder
    torch.manual_seed(0)
    mefa = MEFA(cfg.mefa, e.n_tokens, e.d_model, cfg.lm.hidden).eval()
    f = torch.randn(1, e.n_tokens, e.d_model)
    idx = torch.tensor([[1, 4, 9]])
    a = mefa(f, f, idx, torch.ones(1, 3, dtype=torch.bool))
    assert a.shape == (1, 3, cfg.lm.hidden)
    # the same queries padded with two junk slots give the same outputs for the real ones
    idx_p = torch.tensor([[1, 4, 9, 0, 0]])
    valid = torch.tensor([[True, True, True, False, False]])
    b = mefa(f, f, idx_p, valid)
    assert torch.allclose(a, b[:, :3], atol=1e-5)
    # TE is live: another history changes the result
    c = mefa(f, torch.randn_like(f), idx, torch.ones(1, 3, dtype=torch.bool))
    assert (a - c).abs().max() > 1e-4


def _reconstruction_setup(seed=0):
    from vldrive.config import PruningConfig
    from vldrive.pruning import TokenReconstructor
    torch.manual_seed(seed)
    n, c, h = 8, 16, 12
    rec = TokenReconstructor(n, c, h, PruningConfig(rec_layers=1, rec_heads=2, rec_ffn_dim=32))
    hard = torch.tensor([[1, 0, 1, 0, 0, 1, 0, 0]], dtype=torch.float32)
    idx, valid, _ = pack_kept(hard)
    fv = torch.randn(1, idx.shape[1], h)
    feats = torch.randn(1, n, c)
    return rec, hard, idx, valid, fv, feats


def _mask_grad(rec, hard, idx, valid, fv, feats):
    # the straight-through mask: value exactly `hard`, gradient 1 w.r.t. `soft`
    soft = torch.full_like(hard, 0.5, requires_grad=True)
    mask = hard + (soft - soft.detach())
    out = rec(fv, idx, valid, mask, feats)
    # L_rec over the pruned tokens against a FIXED target, so that F can reach the mask's
    # gradient only through the reconstruction's input (eq. 8), not through the loss
    target = torch.linspace(-1, 1, out.numel()).reshape(out.shape)
    ((out - target) ** 2 * (1 - hard)[..., None]).sum().backward()
    return out.detach(), soft.grad[0].clone()


def test_reconstruction_input_is_eq8():
    # forward value: MLP(F^v) at kept positions, e at pruned ones (F enters only the gradient)
    rec, hard, idx, valid, fv, feats = _reconstruction_setup()
    out, _ = _mask_grad(rec, hard, idx, valid, fv, feats)
    out2, _ = _mask_grad(rec, hard, idx, valid, fv, feats + 100.0)
    assert torch.allclose(out, out2, atol=1e-5)


def test_reconstruction_gradient_to_a_pruned_mask_depends_on_its_content():
    # paper eq. 8: ∂F^rec_j/∂M_j = F_j − e_j for a pruned token j, so the reconstruction loss's
    # pull on that token's keep decision changes with the token's own features; a version that
    # builds ⟨MLP(F^v), F⟩ without F gives −e_j whatever F_j is
    rec, hard, idx, valid, fv, feats = _reconstruction_setup()
    _, g = _mask_grad(rec, hard, idx, valid, fv, feats)
    changed = feats.clone()
    changed[0, 3] += torch.randn(feats.shape[-1]) * 3.0              # token 3 is pruned
    _, g2 = _mask_grad(rec, hard, idx, valid, fv, changed)
    assert (g2[3] - g[3]).abs() > 1e-3
    assert torch.allclose(g2[[0, 2, 5]], g[[0, 2, 5]])               # kept tokens: MLP(F^v)
    # and it is the content term: with F_j = e_j, ⟨·⟩_j − e_j = 0 and M_j gets no gradient
    same = feats.clone()
    same[0, 3] = rec.mask_embed.detach()[3]
    _, g3 = _mask_grad(rec, hard, idx, valid, fv, same)
    assert g3[3].abs() < 1e-6 and g3[1].abs() > 1e-6
