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
