"""apps/data/clips.py: training clips lay out the LM sequence exactly as the server does, so a
served session replayed through the training code path gives the outputs the server gave."""
import numpy as np
import pytest
import torch

from apps.data.clips import ClipSampler

from model_helpers import decisive_model

INSTR = [5, 17, 33, 2, 9, 41]
TOL = 1e-4


@pytest.fixture(scope="module")
def model():
    return decisive_model()


def _entry(start, end):
    return {"start_frame": start, "end_frame": end, "route_path": "route_0",
            "instruction": "Turn left at the next intersection.", "route_no": 0}


def test_lm_frames_are_the_served_commits_plus_the_newest():
    s = ClipSampler([_entry(3, 40)], {}, max_frames=10, stride=2)
    # a clip ending at an odd distance from the instruction's start: the committed frames
    # (3, 5, 7, ...) plus the newest (12), which sits 0.1 s after the last committed one
    c = s.clip(_entry(3, 40), 12, False)
    assert c.frames.tolist() == list(range(3, 13))
    assert [int(f) for f, m in zip(c.frames, c.lm) if m] == [3, 5, 7, 9, 11, 12]
    c = s.clip(_entry(3, 40), 30, False)           # truncated to max_frames: same phase
    assert [int(f) for f, m in zip(c.frames, c.lm) if m] == [21, 23, 25, 27, 29, 30]
    c = s.clip(_entry(3, 40), 29, False)
    assert [int(f) for f, m in zip(c.frames, c.lm) if m] == [21, 23, 25, 27, 29]


@pytest.mark.parametrize("window", [1000, 4])
def test_a_served_session_replayed_through_the_training_path(model, window):
    T = 13
    e = model.cfg.encoder
    feats = torch.randn(1, T, e.n_tokens, e.d_model, generator=torch.Generator().manual_seed(3))
    st = model.new_session(frame_window=window, lm_frame_stride=2)
    model.set_instruction(st, INSTR)
    served = [model.step([st], feats[:, t], clear_on_end=False)[0] for t in range(T)]
    sampler = ClipSampler([_entry(0, T - 1)], {}, max_frames=T, stride=2)
    old_layout_differs = False
    for last in range(T):
        spec = sampler.clip(_entry(0, T - 1), last, False)
        clip = feats[:, spec.frames]
        lm = torch.from_numpy(spec.lm)[None]
        with torch.no_grad():                      # as apps/train.py runs the model
            out = model.forward_clip(clip, [[(0, INSTR)]], lm_frames=lm, window=window,
                                     sample=False, lm_only=True)
        assert (out.waypoints[0, -1] - served[last].waypoints).abs().max() <= TOL, last
        assert (out.end_logits[0, -1] - served[last].end_logits).abs().max() <= TOL, last
        # the layout this replaced (every 2nd frame counted back from the newest) is another
        # sequence on odd frames: the replay would not match there
        back = torch.from_numpy(((len(spec.frames) - 1 - np.arange(len(spec.frames))) % 2) == 0)
        if last % 2 == 1:
            with torch.no_grad():
                o2 = model.forward_clip(clip, [[(0, INSTR)]], lm_frames=back[None],
                                        window=window, sample=False, lm_only=True)
            old_layout_differs |= bool((o2.waypoints[0, -1] - served[last].waypoints)
                                       .abs().max() > 1e-3)
    assert old_layout_differs


def test_without_ddia_clips_hold_the_window_and_replay_as_served(model):
    """w/o DDIA (plain causal attention) is served its window's sequence run again each step
    (VLDrive._causal_last_hidden). Clips cut to the window's LM frames (max_lm_frames, what
    apps/train.py sets for that row) replay the served session, past eviction too; an uncut
    clip lets its last frames see evicted ones and does not."""
    import copy

    from vldrive.config import ablate
    m = copy.deepcopy(model)
    ablate(m.cfg, "ddia")
    m.eval()
    T, window = 17, 4
    e, Z = m.cfg.encoder, m.cfg.mefa.memory_frames
    feats = torch.randn(1, T, e.n_tokens, e.d_model, generator=torch.Generator().manual_seed(7))
    st = m.new_session(frame_window=window, lm_frame_stride=2)
    m.set_instruction(st, INSTR)
    served = [m.step([st], feats[:, t], clear_on_end=False)[0] for t in range(T)]
    assert any(o.evicted_frames for o in served)
    cut = ClipSampler([_entry(0, T - 1)], {}, max_frames=T, stride=2, memory_frames=Z,
                      max_lm_frames=window)
    uncut = ClipSampler([_entry(0, T - 1)], {}, max_frames=T, stride=2, memory_frames=Z)
    uncut_differs = False
    for last in range(T):
        outs = []
        for sampler in (cut, uncut):
            spec = sampler.clip(_entry(0, T - 1), last, False)
            with torch.no_grad():
                outs.append(m.forward_clip(feats[:, spec.frames], [[(spec.warm, INSTR)]],
                                           lm_frames=torch.from_numpy(spec.lm)[None],
                                           window=window, sample=False, lm_only=True))
            if sampler is cut:
                assert 1 <= spec.lm.sum() <= window and spec.lm[spec.warm]
        new, old = outs
        assert (new.waypoints[0, -1] - served[last].waypoints).abs().max() <= TOL, last
        assert (new.end_logits[0, -1] - served[last].end_logits).abs().max() <= TOL, last
        uncut_differs |= bool((old.waypoints[0, -1] - served[last].waypoints).abs().max() > 1e-3)
    assert uncut_differs


def test_max_lm_frames_keeps_the_last_lm_frames_and_the_phase():
    s = ClipSampler([_entry(3, 40)], {}, max_frames=30, stride=2, memory_frames=4,
                    max_lm_frames=3)
    c = s.clip(_entry(3, 40), 30, False)        # LM frames ... 25, 27, 29, 30: keep the last 3
    assert [int(f) for f, m in zip(c.frames, c.lm) if m] == [27, 29, 30]
    assert c.frames[c.warm] == 27 and c.warm == 4 and c.frames[0] == 23
    c = s.clip(_entry(3, 40), 29, False)
    assert [int(f) for f, m in zip(c.frames, c.lm) if m] == [25, 27, 29]


INSTR_B = [11, 12, 13]
NOTICE = [7, 8, 99]


def test_memory_bank_carried_in_across_instructions_as_served(model):
    # route: instruction A on frames 0-7, then B from frame 8 (and a notice at frame 10). The
    # server's memory bank keeps the last Z sensor frames across the instruction change: a
    # clip of B must lead with the Z frames before it (A's) to reproduce what it served
    T, k, notice_at = 22, 8, 10
    e = model.cfg.encoder
    Z = model.cfg.mefa.memory_frames
    feats = torch.randn(1, T, e.n_tokens, e.d_model, generator=torch.Generator().manual_seed(5))
    for window in (1000, 3):
        st = model.new_session(frame_window=window, lm_frame_stride=2)
        model.set_instruction(st, INSTR)
        served = [model.step([st], feats[:, t], clear_on_end=False,
                             instructions=[INSTR_B if t == k else None],
                             notices=[NOTICE if t == notice_at else None])[0]
                  for t in range(T)]
        entry = dict(_entry(k, T - 1))
        warm = ClipSampler([entry], {"route_0": [(notice_at, "n")]}, max_frames=T, stride=2,
                           memory_frames=Z)
        cold = ClipSampler([entry], {"route_0": [(notice_at, "n")]}, max_frames=T, stride=2)
        for last in range(k, T):
            spec, c = warm.clip(entry, last, False), cold.clip(entry, last, False)
            assert spec.warm == min(Z, k) and c.warm == 0
            assert spec.frames[spec.warm] == k and not spec.lm[:spec.warm].any()
            outs = []
            for sp in (spec, c):
                texts = [[(sp.warm, INSTR_B)] + [(i, NOTICE) for i, _ in sp.notices]]
                with torch.no_grad():
                    outs.append(model.forward_clip(feats[:, sp.frames], texts,
                                                   lm_frames=torch.from_numpy(sp.lm)[None],
                                                   window=window, sample=False, lm_only=True))
            new, old = outs
            assert (new.waypoints[0, -1] - served[last].waypoints).abs().max() <= TOL, last
            assert (new.end_logits[0, -1] - served[last].end_logits).abs().max() <= TOL, last
            if last < k + Z:         # later, the newest frame's bank lies inside the clip
                assert (old.waypoints[0, -1] - served[last].waypoints).abs().max() > 1e-4, last


def test_a_notice_before_a_truncated_clip_is_carried_in():
    # the server keeps a notice until the instruction ends; a clip cut by max_frames that
    # starts after the notice still has it (at its first frame), one from before the
    # instruction's start is gone, as the server drops notices with a new instruction
    entry = _entry(20, 80)
    s = ClipSampler([entry], {"route_0": [(15, "old"), (30, "a"), (60, "b")]}, max_frames=10,
                    stride=2, memory_frames=4)
    c = s.clip(entry, 50, False)
    assert c.frames[0] == 41 - 4 and c.warm == 4
    assert c.notices == [(4, "a")]
    c = s.clip(entry, 65, False)
    assert c.notices == [(4, "a"), (4 + 60 - 56, "b")]


def test_route_weight_sets_each_routes_share_of_the_clips():
    """route_weight multiplies an entry's length weight: route 1 at ×3 takes 3/4 of the clips
    of two equal entries (and exactly that probability); all-zero weights are refused."""
    a = _entry(0, 59)
    b = dict(_entry(0, 59), route_path="route_1", route_no=1)
    s = ClipSampler([a, b], {}, max_frames=20, stride=2, route_weight=lambda r: 3.0 if r else 1.0)
    np.testing.assert_allclose(s.p, [0.25, 0.75])
    rng = np.random.default_rng(0)
    share = np.mean([s.sample(rng).route_no == 1 for _ in range(4000)])
    assert abs(share - 0.75) < 0.03, share
    assert ClipSampler([a, b], {}, max_frames=20).p.tolist() == [0.5, 0.5]
    with pytest.raises(ValueError, match="^route_weight: every entry has weight 0"):
        ClipSampler([a, b], {}, max_frames=20, route_weight=lambda r: 0.0)
