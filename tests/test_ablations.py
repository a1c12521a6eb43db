"""The paper's Table 3 ablations (vldrive.config.ABLATIONS) as real model variants: each does
what its row says (all tokens kept; no memory bank / temporal encoding; plain causal
attention),
serves incrementally exactly as its full forward computes, trains, and round-trips through a
checkpoint with the ablation recorded in its config."""
import copy

import pytest
import torch

from model_helpers import clip_feats, decisive_model
from vldrive.checkpoint import load_checkpoint, save_checkpoint
from vldrive.config import ABLATIONS, ConfigError, VLDriveConfig, ablate
from vldrive.losses import vldrive_loss
from vldrive.model import VLDrive
from vldrive.tokenizer import default_tokenizer

TOL = 1e-4
INSTR = [5, 17, 33, 2, 9, 41]
NOTICE = [7, 8, 99]


@pytest.fixture(scope="module")
def base():
    return decisive_model()


def variant(base: VLDrive, name: str) -> VLDrive:
    m = copy.deepcopy(base)
    ablate(m.cfg, name)
    return m.eval()


def stream(model, feats, window=1000, stride=1, notice_at=10):
    st = model.new_session(frame_window=window, lm_frame_stride=stride)
    model.set_instruction(st, INSTR)
    outs = []
    for t in range(feats.shape[1]):
        n = NOTICE if t == notice_at else None
        outs.append(model.step([st], feats[:, t], clear_on_end=False, notices=[n])[0])
    return outs


@pytest.mark.parametrize("name", ["ccdp", "mefa"])
@pytest.mark.parametrize("window", [1000, 12])
def test_each_ablation_serves_as_its_full_forward(base, name, window):
    m = variant(base, name)
    T = 30
    feats = clip_feats(m, T, seed=3)
    outs = stream(m, feats, window=window)
    with torch.no_grad():
        full = m.forward_clip(feats, [[(0, INSTR), (10, NOTICE)]], window=window, sample=False)
    for t, o in enumerate(outs):
        assert (o.waypoints - full.waypoints[0, t]).abs().max().item() <= TOL, (name, t)
        assert (o.end_logits - full.end_logits[0, t]).abs().max().item() <= TOL, (name, t)
        assert o.kept_tokens == int(full.keep[0, t].sum())
    # … and it is a different model from the full one on the same weights
    ref = stream(base, feats, window=window)
    assert max((a.waypoints - b.waypoints).abs().max().item() for a, b in zip(outs, ref)) > 1e-4


def test_without_ccdp_every_token_is_kept_and_no_pruning_loss(base):
    m = variant(base, "ccdp")
    n = m.cfg.encoder.n_tokens
    outs = stream(m, clip_feats(m, 6, seed=1))
    assert {o.kept_tokens for o in outs} == {n}
    assert {o.kept_tokens for o in stream(base, clip_feats(m, 6, seed=1))} != {n}
    m.train()
    feats = clip_feats(m, 6, seed=2)
    out = m.forward_clip(feats, [[(0, INSTR)]])
    assert bool((out.keep == 1).all())
    terms = vldrive_loss(out, torch.zeros(1, 6, 5, 2), torch.zeros(1, 6, dtype=torch.long), m.cfg)
    assert float(terms.prun) == 0.0 and float(terms.rec) == 0.0
    terms.total.backward()
    assert all(p.grad is None for p in m.scorer.parameters())       # the scorer is out


def test_without_mefa_the_memory_bank_and_te_do_not_matter(base):
    """With MEFA the history changes the prediction; without it, a session with a full memory
    bank and a fresh one predict the same from the same frame (only the LM's own cache is
    different, so both see the same single frame here: window 1)."""
    feats = clip_feats(base, 12, seed=5)
    for model, differs in ((base, True), (variant(base, "mefa"), False)):
        warm = model.new_session(frame_window=1)
        model.set_instruction(warm, INSTR)
        for t in range(11):
            model.step([warm], feats[:, t], clear_on_end=False)
        fresh = model.new_session(frame_window=1)
        model.set_instruction(fresh, INSTR)
        with torch.no_grad():
            a = model.step([warm], feats[:, -1], clear_on_end=False)[0]
            b = model.step([fresh], feats[:, -1], clear_on_end=False)[0]
        assert ((a.waypoints - b.waypoints).abs().max().item() > 1e-5) == differs
    m = variant(base, "mefa").train()
    out = m.forward_clip(clip_feats(m, 4, seed=2), [[(0, INSTR)]])
    out.waypoints.sum().backward()
    assert all(p.grad is None for p in m.mefa.temporal.parameters())
    assert all(p.grad is not None for p in m.mefa.layers[0].cross_kv.parameters())  # F alone


def test_without_ddia_is_plain_causal_attention_and_not_served_incrementally(base):
    """w/o DDIA trains (the full forward's causal mode, checked against transformers'
    LlamaModel elsewhere) but has no cached serving path yet: a step says so by field."""
    m = variant(base, "ddia")
    assert m.cfg.lm.attention == "causal" and base.cfg.lm.attention == "ddia"
    feats = clip_feats(m, 4, seed=2)
    with torch.no_grad():
        a = m.forward_clip(feats, [[(0, INSTR)]], sample=False)
        b = base.forward_clip(feats, [[(0, INSTR)]], sample=False)
    assert (a.waypoints - b.waypoints).abs().max().item() > 1e-4
    st = m.new_session()
    m.set_instruction(st, INSTR)
    with pytest.raises(ValueError, match=r"^lm\.attention: incremental steps need 'ddia'"):
        m.step([st], feats[:, 0])


def test_ablation_round_trips_through_a_checkpoint(base, tmp_path):
    m = variant(base, "mefa")
    ablate(m.cfg, "ccdp")
    save_checkpoint(m, str(tmp_path / "ck"), default_tokenizer())
    back, _ = load_checkpoint(str(tmp_path / "ck"))
    assert back.cfg.mefa.enabled is False and back.cfg.pruning.enabled is False
    feats = clip_feats(m, 5, seed=9)
    a, b = stream(m, feats), stream(back.eval(), feats)
    assert all(torch.equal(x.waypoints, y.waypoints) for x, y in zip(a, b))


def test_unknown_ablation_is_refused_naming_it():
    cfg = VLDriveConfig.from_name("vldrive-tiny")
    with pytest.raises(ConfigError, match=r"^ablate: unknown ablation 'qformer'"):
        ablate(cfg, "ccdp", "qformer")
    assert cfg.pruning.enabled          # nothing applied when one name is bad
