"""The model core's session object (vldrive/session.py) and the step that changes it.

(a) a failed step — an exception anywhere in it, or a non-finite output for one session —
    leaves that session bit-identical (every tensor, every field, controller included), also
    when its frame carried an instruction or a notice; on an exception its batch-mates too;
(b) texts carried by the frame (applied inside the step) equal texts set between frames, bit
    for bit; the end-of-instruction clearing; the controller and frame index inside the step;
    the one text validation (`check_text`); the state stays outside nn.Modules.
(The store of the service's sessions: tests/test_sessions.py; the caches: test_kv_cache.py.)
"""
import pytest
import torch

from model_helpers import assert_same, clip_feats, decisive_model, snapshot
from vldrive.control import Controller
from vldrive.errors import FieldError
from vldrive.session import EMPTY_TEXT, DriveSession, Text, check_text
from vldrive.tokenizer import default_tokenizer

INSTR = [5, 17, 33, 2, 9, 41]
NOTICE = [7, 8, 99]


@pytest.fixture(scope="module")
def model():
    return decisive_model()


@pytest.fixture(scope="module")
def tok():
    return default_tokenizer()


def run_stream(model, feats, *, window, stride, instr=INSTR, speed=None):
    st = model.new_session(frame_window=window, lm_frame_stride=stride)
    model.set_instruction(st, instr)
    outs = []
    for t in range(feats.shape[1]):
        outs.append(model.step([st], feats[:, t], clear_on_end=False,
                               speeds=None if speed is None else [speed])[0])
    return st, outs


def batch(feats, t):
    return torch.cat([f[:, t] for f in feats], dim=0)


def three_sessions(model, tok):
    """Sessions at different histories, stride phases and text, controllers stepped."""
    out = []
    for i, (frames, window, stride, text) in enumerate(
            [(3, 40, 2, "Turn left at the next intersection."), (6, 4, 1, "Follow the road."),
             (5, 3, 3, "Stop at the light.")]):
        st = model.new_session(window, stride, vehicle_id=f"car-{i}", seed=i)
        model.set_instruction(st, model.check_text(text, "instruction", tok))
        f = clip_feats(model, frames, seed=40 + i)
        for t in range(frames):
            model.step([st], f[:, t], speeds=[2.0 + i], frame_indices=[t])
        out.append(st)
    model.add_notice(out[2], model.check_text("Watch the cyclist.", "notice", tok,
                                              out[2].text_length))
    return out


# ---------------------------------------------------------------------------- moved here
def test_failed_step_leaves_state_untouched(model):
    feats = clip_feats(model, 4, seed=8)
    st, _ = run_stream(model, feats, window=40, stride=1)
    snap = st.clone()
    with pytest.raises(RuntimeError):
        model.step([st], torch.randn(1, 5, 7))          # wrong feature shape
    assert st.frames_seen == snap.frames_seen and st.vis.n_tokens == snap.vis.n_tokens
    assert len(st.memory) == len(snap.memory)
    a = model.step([st], feats[:, 0], clear_on_end=False)[0]
    b = model.step([snap], feats[:, 0], clear_on_end=False)[0]
    assert torch.equal(a.waypoints, b.waypoints)


def test_text_limits_named(model):
    st = model.new_session()
    with pytest.raises(ValueError, match=r"^instruction: 129 text tokens exceed the limit of 128"):
        model.set_instruction(st, [1] * 129)
    with pytest.raises(ValueError, match=r"^notice: token id 512 outside the vocabulary"):
        model.add_notice(st, [512])
    assert st.text.length == 0


def test_clone_is_independent_and_nbytes_counted(model):
    f0 = clip_feats(model, 5, seed=7)
    st, _ = run_stream(model, f0, window=40, stride=1)
    assert st.nbytes() > 0
    snap = st.clone()
    assert_same(snapshot(snap), snapshot(st))
    f = clip_feats(model, 3, seed=8)
    model.add_notice(st, [9, 9])
    for t in range(3):
        model.step([st], f[:, t], clear_on_end=False, speeds=[3.0])
    fresh, _ = run_stream(model, f0, window=40, stride=1)
    a = model.step([snap], f[:, 0], clear_on_end=False)[0]
    b = model.step([fresh], f[:, 0], clear_on_end=False)[0]
    assert torch.equal(a.waypoints, b.waypoints)
    assert snap.text.length == len(INSTR) and snap.vis.n_frames == 6
    assert snap.controller.state_dict() == Controller().state_dict()   # st's PID moved alone


# ---------------------------------------------------------------------------- (a) failures
@pytest.mark.parametrize("failure", ["features", "controller", "text_overflow"])
def test_failed_step_leaves_every_session_bit_identical(model, tok, failure):
    """An exception in the step — early (the features), late (a controller refusing the
    speed, after the LM ran) or while prefilling a text — changes no session of the batch,
    though two of them carried an instruction / a notice."""
    states = three_sessions(model, tok)
    before = [snapshot(s) for s in states]
    feats = [clip_feats(model, 1, seed=90 + i) for i in range(3)]
    x = batch(feats, 0)
    speeds = [3.0, 3.0, 3.0]
    instructions = [model.check_text("Turn right.", "instruction", tok), None, None]
    notices = [model.check_text("Mind the bus.", "notice", tok, len(instructions[0].ids)),
               model.check_text("Slow down.", "notice", tok, states[1].text_length), None]
    if failure == "features":
        x, err, msg = torch.randn(3, 5, 7), RuntimeError, None
    elif failure == "controller":                    # refused by the controller, last of all
        speeds[2], err, msg = -1.0, ValueError, r"^speed: must be finite and >= 0"
    else:
        # a Text made by hand, past the text cache (check_text would have refused it)
        notices[2] = Text("", tuple([1] * (model.cfg.lm.max_text_tokens - 1)))
        err, msg = ValueError, r"^text: \d+ tokens exceed the cache capacity 128"
    with pytest.raises(err, match=msg):
        model.step(states, x, instructions=instructions, notices=notices, speeds=speeds,
                   frame_indices=[100, 100, 100])
    for i, (s, b) in enumerate(zip(states, before)):
        assert_same(snapshot(s), b, f"session[{i}]")


@pytest.mark.parametrize("text", ["instruction", "notice", "both"])
def test_non_finite_frame_with_text_changes_nothing_batch_mates_commit(model, tok, text):
    states = three_sessions(model, tok)
    alone = [s.clone() for s in states]
    before = snapshot(states[0])
    feats = [clip_feats(model, 1, seed=70 + i) for i in range(3)]
    x = batch(feats, 0)
    x[0, 3, 2] = float("nan")                        # session 0's features are not finite
    ins = model.check_text("Turn right.", "instruction", tok)
    instructions = [ins if text != "notice" else None, None, ins]
    base0 = len(ins.ids) if text != "notice" else states[0].text_length
    notices = [model.check_text("Mind the bus.", "notice", tok, base0)
               if text != "instruction" else None,
               model.check_text("Slow down.", "notice", tok, states[1].text_length), None]
    kw = dict(clear_on_end=False, speeds=[3.0] * 3, frame_indices=[50, 51, 52])
    got = model.step(states, x, instructions=instructions, notices=notices, **kw)
    assert [r.ok for r in got] == [False, True, True]
    assert got[0].control is None and not got[0].committed
    assert_same(snapshot(states[0]), before, "session[0]")
    for b in (1, 2):                                 # as if stepped without session 0
        want = model.step([alone[b]], feats[b][:, 0], instructions=[instructions[b]],
                          notices=[notices[b]], clear_on_end=False, speeds=[3.0],
                          frame_indices=[50 + b])[0]
        assert (got[b].waypoints - want.waypoints).abs().max().item() <= 1e-5
        assert (got[b].kept_tokens, got[b].committed) == (want.kept_tokens, want.committed)
        assert abs(got[b].control.steer - want.control.steer) <= 1e-5
        s, a = states[b], alone[b]
        assert (s.text_ids, s.instruction, s.notices, s.frames_seen, s.frames_since_reset,
                s.last_frame_index, s.vis.n_tokens, s.vis.next_pos) == \
            (a.text_ids, a.instruction, a.notices, a.frames_seen, a.frames_since_reset,
             a.last_frame_index, a.vis.n_tokens, a.vis.next_pos)
    assert states[2].instruction == "Turn right." and states[2].notices == []
    assert states[1].notices == ["Slow down."]


# ---------------------------------------------------------------------------- (b) texts in the step
EVENTS = {1: [(0, "instruction", "Turn right at the junction."), (1, "notice", "Slow down.")],
          2: [(2, "instruction", "Change to the left lane."), (2, "notice", "Mind the bus.")],
          4: [(0, "notice", "Watch the cyclist."), (1, "instruction", "Stop at the light.")]}


def test_texts_in_the_step_equal_texts_between_frames(model, tok):
    """What the engine used to do (set the frame's instruction / notice, then step) and the
    step that takes them give the same outputs and the same sessions, bit for bit."""
    between = three_sessions(model, tok)
    inside = [s.clone() for s in between]
    K = 6
    feats = [clip_feats(model, K, seed=80 + i) for i in range(3)]
    for t in range(K):
        ins, nos = [None] * 3, [None] * 3
        for b, kind, text in EVENTS.get(t, []):
            if kind == "instruction":
                ins[b] = model.check_text(text, "instruction", tok)
                model.set_instruction(between[b], ins[b])
            else:
                base = len(ins[b].ids) if ins[b] else inside[b].text_length
                nos[b] = model.check_text(text, "notice", tok, base)
                model.add_notice(between[b], nos[b])
        kw = dict(speeds=[2.5] * 3, frame_indices=[10 + t] * 3)
        a = model.step(between, batch(feats, t), **kw)
        b = model.step(inside, batch(feats, t), instructions=ins, notices=nos, **kw)
        for ra, rb in zip(a, b):
            assert torch.equal(ra.waypoints, rb.waypoints) and torch.equal(ra.end_logits,
                                                                            rb.end_logits)
            assert (ra.committed, ra.evicted_frames, ra.control) == \
                (rb.committed, rb.evicted_frames, rb.control)
    for i, (x, y) in enumerate(zip(between, inside)):
        assert_same(snapshot(x), snapshot(y), f"session[{i}]")
    assert inside[1].instruction == "Stop at the light." and inside[1].notices == []
    assert inside[0].notices == ["Watch the cyclist."]
    assert inside[2].text_ids[0] == list(tok.encode("Change to the left lane."))


def test_end_of_instruction_clears_notices_once_frame_notice_included(model, tok):
    st, _ = run_stream(model, clip_feats(model, 4, seed=3), window=40, stride=1)
    model.add_notice(st, model.check_text("Slow down.", "notice", tok, st.text_length))
    late = model.check_text("Mind the bus.", "notice", tok, st.text_length)
    keep = st.clone()
    f = clip_feats(model, 1, seed=4)
    thr = model.cfg.end_threshold
    model.cfg.end_threshold = 1e-6      # force the flag to fire
    try:
        r = model.step([st], f[:, 0], notices=[late])[0]
        k = model.step([keep], f[:, 0], notices=[late], clear_on_end=False)[0]
    finally:
        model.cfg.end_threshold = thr
    assert r.end_fired and k.end_fired and r.committed
    # the frame's notice was attended to, then the instruction ended: notices go
    assert st.notices == [] and st.text_ids == [INSTR] and st.text.segment_lengths == [6]
    assert st.vis.n_frames == 0 and st.vis.next_pos == 0 and st.commits_next
    assert st.frames_seen == 5 and len(st.memory) == 5
    assert keep.notices == ["Slow down.", "Mind the bus."] and len(keep.text_ids) == 3
    assert torch.equal(r.waypoints, k.waypoints)


def test_controller_and_frame_index_inside_the_step(model):
    st, _ = run_stream(model, clip_feats(model, 3, seed=5), window=40, stride=1, speed=4.0)
    ref = st.controller.copy()
    f = clip_feats(model, 2, seed=6)
    r = model.step([st], f[:, 0], speeds=[4.0], frame_indices=[7])[0]
    want = ref.step(r.waypoints.numpy(), 4.0)
    assert r.control == want and st.last_frame_index == 7
    assert st.controller.state_dict() == ref.state_dict()
    before = st.controller.state_dict()
    r = model.step([st], f[:, 1])[0]                 # no speed: the controller is not run
    assert r.control is None and st.controller.state_dict() == before
    assert st.last_frame_index == 7 and st.frames_seen == 5
    with pytest.raises(ValueError, match=r"^notices: 1 entries != 2 sessions"):
        model.step([st, st.clone()], torch.cat([f[:, 0]] * 2), notices=[None])


def test_session_state_stays_outside_modules(model):
    """Stepping sessions changes no parameter or buffer of the model, and a session holds
    no nn.Module (snapshot() refuses one)."""
    weights = snapshot(dict(model.state_dict()))
    names = [n for n, _ in model.named_buffers()]
    st, _ = run_stream(model, clip_feats(model, 3, seed=9), window=4, stride=2, speed=1.0)
    model.add_notice(st, NOTICE)
    snapshot(st)
    assert_same(snapshot(dict(model.state_dict())), weights, "model")
    assert [n for n, _ in model.named_buffers()] == names
    assert not any(isinstance(v, torch.nn.Module) for v in vars(st).values())


# ---------------------------------------------------------------------------- check_text
def test_check_text_one_validation(tok):
    lim = dict(max_tokens=16, vocab_size=tok.vocab_size, tokenizer=tok)
    t = check_text("Turn left.".encode(), "instruction", **lim)
    assert t == Text("Turn left.", tuple(tok.encode("Turn left.")))
    assert check_text([3, 4], "notice", **lim) == Text("", (3, 4))
    text = "Turn left at the next intersection."
    n = len(tok.encode(text))
    assert check_text(text, "notice", base=16 - n, **lim).ids == tuple(tok.encode(text))
    with pytest.raises(FieldError) as e:             # one token more than the budget left
        check_text(text, "notice", base=17 - n, **lim)
    assert e.value.field == "notice"
    assert str(e.value) == f"notice: 17 text tokens exceed the limit of 16 ({17 - n} already " \
                           f"in this session)"
    for raw, msg in [("   ", "instruction: must not be empty"),
                     (b"\xff", "instruction: not valid UTF-8"),
                     (7, "instruction: must be a string, got int"),
                     ("x " * 40, "instruction: too long (")]:
        with pytest.raises(FieldError) as e:
            check_text(raw, "instruction", **lim)
        assert e.value.field == "instruction" and str(e.value).startswith(msg), str(e.value)
    with pytest.raises(FieldError, match=r"^notice: token id 9 outside the vocabulary \[0, 8\)"):
        check_text([1, 9], "notice", max_tokens=16, vocab_size=8)
    with pytest.raises(TypeError):
        check_text("no tokenizer", "notice", max_tokens=16, vocab_size=8)


def test_new_session_defaults_and_counters(model):
    st = model.new_session(vehicle_id="ego", seed=5)
    assert isinstance(st, DriveSession) and model.new_state is not None
    assert (st.frame_window, st.lm_frame_stride) == (model.cfg.frame_window,
                                                      model.cfg.lm_frame_stride)
    assert (st.vehicle_id, st.seed, st.frames_seen, st.last_frame_index) == ("ego", 5, 0, -1)
    assert (st.instruction, st.notices, st.text_ids) == ("", [], [])
    model.set_instruction(st, EMPTY_TEXT)            # a session opened without instruction
    assert st.text_ids == [[]] and st.text.segment_lengths == [0] and st.text_length == 0
    with pytest.raises(ValueError, match="^frame_window: must be >= 1"):
        model.new_session(0)
    assert torch.isfinite(model.step([st], clip_feats(model, 1, 2)[:, 0])[0].waypoints).all()
