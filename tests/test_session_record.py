"""DriveSession serialisation (vldrive/session.py): snapshot + deltas rebuild a session bit for
bit, and the rebuilt session steps on exactly like the original.

The journal (service/journal.py) stores these bytes; here the model core alone: a session is
stepped with recording on, its snapshot / deltas replayed into a fresh object, and every tensor
(unused ring rows included) and field compared; then both step the same next frames.
"""
import pytest
import torch

from model_helpers import assert_same, clip_feats, decisive_model, snapshot
from vldrive.session import DriveSession

INSTR = [5, 17, 33, 2, 9, 41]
NOTICE = [7, 8, 99]


@pytest.fixture(scope="module")
def model():
    return decisive_model()


def state(s: DriveSession):
    d = snapshot(s)
    d[1].pop("pending")                  # the recording buffer, not session state
    return d


def drive(model, s, feats, t0, t1, *, instr_at=(), notice_at=(), end_at=()):
    outs = []
    for t in range(t0, t1):
        thr = model.cfg.end_threshold
        if t in end_at:
            model.cfg.end_threshold = 1e-6          # force P(end) to fire: the clearing
        try:
            outs.append(model.step([s], feats[:, t], speeds=[1.5 + 0.1 * t], frame_indices=[t],
                                   instructions=[[3, 4, 5 + t] if t in instr_at else None],
                                   notices=[NOTICE if t in notice_at else None])[0])
        finally:
            model.cfg.end_threshold = thr
    return outs


def test_snapshot_round_trip_is_bit_identical_and_steps_on_alike(model):
    f = clip_feats(model, 16, seed=3)
    s = model.new_session(4, 1, vehicle_id="car", seed=7)          # window 4: evictions
    model.set_instruction(s, INSTR)
    drive(model, s, f, 0, 8, instr_at={3}, notice_at={5}, end_at={6})
    r = DriveSession.from_record(s.to_record())
    assert_same(state(r), state(s))
    a = drive(model, s, f, 8, 16, notice_at={10}, end_at={13})
    b = drive(model, r, f, 8, 16, notice_at={10}, end_at={13})
    for x, y in zip(a, b):
        assert torch.equal(x.waypoints, y.waypoints) and x.end_prob == y.end_prob
        assert x.control == y.control
    assert_same(state(r), state(s))


def test_deltas_replayed_on_the_snapshot_rebuild_exactly(model):
    f = clip_feats(model, 20, seed=5)
    s = model.new_session(3, 2, seed=1)                             # stride 2, window 3
    s.pending = []
    model.set_instruction(s, INSTR)
    base = DriveSession.from_record(s.to_record())
    s.take_deltas()                                                 # already in the snapshot
    blobs = []
    outs = drive(model, s, f, 0, 6)
    blobs.append(s.take_deltas())
    model.add_notice(s, NOTICE)                                     # between frames
    blobs.append(s.take_deltas())
    for t in range(6, 14):                                          # one delta per frame
        outs += drive(model, s, f, t, t + 1, instr_at={9}, notice_at={9, 11}, end_at={12})
        blobs.append(s.take_deltas())
    assert any(o.evicted_frames for o in outs) and any(o.end_fired for o in outs)
    for b in blobs:
        base.apply_deltas(b)
    assert_same(state(base), state(s))
    a = drive(model, s, f, 14, 20, notice_at={15})
    b = drive(model, base, f, 14, 20, notice_at={15})
    assert [o.waypoints.tolist() for o in a] == [o.waypoints.tolist() for o in b]
    assert_same(state(base), state(s))


def test_no_commit_no_delta_and_bad_bytes_name_the_record(model):
    s = model.new_session()
    s.pending = []
    assert s.take_deltas() is None
    with pytest.raises(ValueError, match="^record: "):
        DriveSession.from_record(b"\x00" * 16)
    with pytest.raises(ValueError, match="^deltas: "):
        s.apply_deltas(s.to_record())           # a snapshot is not a delta list
