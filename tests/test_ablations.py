"""The paper's Table 3 ablations (vldrive.config.ABLATIONS) as real model variants: each does
what its row says (all tokens kept; no memory bank / temporal encoding; plain causal
attention),
serves exactly as its full forward computes (w/o DDIA by running its window's sequence again each
step, as LMDrive does), trains, and round-trips through a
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


def test_without_ddia_is_plain_causal_attention(base):
    """w/o DDIA trains through the full forward's causal mode (checked against transformers'
    LlamaModel elsewhere): a different model from the full one on the same weights."""
    m = variant(base, "ddia")
    assert m.cfg.lm.attention == "causal" and base.cfg.lm.attention == "ddia"
    feats = clip_feats(m, 4, seed=2)
    with torch.no_grad():
        a = m.forward_clip(feats, [[(0, INSTR)]], sample=False)
        b = base.forward_clip(feats, [[(0, INSTR)]], sample=False)
    assert (a.waypoints - b.waypoints).abs().max().item() > 1e-4


def causal_reference(m, feats, t, window, stride, texts):
    """What serving frame t must give for a causal model: the full forward over frames 0…t
    (so the memory bank is the same) whose LM sequence holds the window's committed frames
    before t and t itself — the sequence LMDrive re-runs at every step."""
    committed = [j for j in range(t) if j % stride == 0][-(window - 1):] if window > 1 else []
    lm = torch.zeros(1, t + 1, dtype=torch.bool)
    lm[0, committed + [t]] = True
    with torch.no_grad():
        out = m.forward_clip(feats[:, :t + 1], [[(a, ids) for a, ids in texts if a <= t]],
                             lm_frames=lm, sample=False)
    return out.waypoints[0, t], out.end_logits[0, t]


@pytest.mark.parametrize("window,stride", [(1000, 1), (1000, 2), (6, 1), (5, 2)])
def test_without_ddia_serves_as_the_sequence_run_again_over_its_window(base, window, stride):
    m = variant(base, "ddia")
    T = 20
    feats = clip_feats(m, T, seed=4)
    outs = stream(m, feats, window=window, stride=stride, notice_at=7)
    texts = [(0, INSTR), (7, NOTICE)]
    for t, o in enumerate(outs):
        wp, end = causal_reference(m, feats, t, window, stride, texts)
        assert (o.waypoints - wp).abs().max().item() <= TOL, (window, stride, t)
        assert (o.end_logits - end).abs().max().item() <= TOL, (window, stride, t)
        assert o.committed == (t % stride == 0)
    # eviction happened where the window is short: the served context really was cut
    if window < T:
        assert any(o.evicted_frames for o in outs)


def test_without_ddia_batched_sessions_equal_each_alone(base):
    """Sessions with different histories (cached frames, a notice, a fresh instruction in the
    batched frame itself) step together as left-padded sequences, each as it would alone."""
    m = variant(base, "ddia")
    feats = clip_feats(m, 12, seed=6)

    def session(n_frames, notice_at=None):
        st = m.new_session(frame_window=8, lm_frame_stride=2)
        m.set_instruction(st, INSTR)
        for t in range(n_frames):
            m.step([st], feats[:, t], clear_on_end=False,
                   notices=[NOTICE if t == notice_at else None])
        return st
    make = [lambda: session(9, notice_at=4), lambda: session(2), lambda: session(5)]
    texts = [dict(), dict(notices=[None, None, NOTICE]), dict(instructions=[None, [3, 4], None])]
    alone = []
    for i, mk in enumerate(make):
        st = mk()
        kw = {k: [v[i]] for k, v in {**texts[1], **texts[2]}.items()}
        alone.append(m.step([st], feats[:, 11], clear_on_end=False, **kw)[0])
    sts = [mk() for mk in make]
    batched = m.step(sts, feats[:, 11].expand(3, -1, -1), clear_on_end=False,
                     notices=[None, None, NOTICE], instructions=[None, [3, 4], None])
    for a, b in zip(alone, batched):
        assert (a.waypoints - b.waypoints).abs().max().item() <= TOL
        assert (a.end_logits - b.end_logits).abs().max().item() <= TOL
    # the new instruction started session 1's frames over; the others kept theirs
    assert [s.cached_frames for s in sts] == [5, 1, 3]


def test_without_ddia_session_survives_its_record_and_deltas(base):
    """A causal session's cached frames travel in its snapshot and deltas (the journal): the
    rebuilt session steps bit-identically, and an ended instruction clears them."""
    m = variant(base, "ddia")
    feats = clip_feats(m, 10, seed=8)
    st = m.new_session(frame_window=4, lm_frame_stride=1)
    m.set_instruction(st, INSTR)
    for t in range(3):
        m.step([st], feats[:, t], clear_on_end=False)
    snap = st.to_record()
    st.pending = []
    for t in range(3, 7):
        m.step([st], feats[:, t], clear_on_end=False, notices=[NOTICE if t == 4 else None])
    from vldrive.session import DriveSession
    back = DriveSession.from_record(snap)
    back.apply_deltas(st.take_deltas())
    assert back.cached_frames == st.cached_frames == 3
    a = m.step([st], feats[:, 7], clear_on_end=False)[0]
    b = m.step([back], feats[:, 7], clear_on_end=False)[0]
    assert torch.equal(a.waypoints, b.waypoints) and torch.equal(a.end_logits, b.end_logits)
    st.end_instruction()
    assert st.cached_frames == 0 and len(st.frames) == 0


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
