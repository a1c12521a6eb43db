"""Counterfactual instruction labels (apps.data.counterfactual): a junction's sibling routes in
the route's own environment, the expert's plan for each from the same state while the routes
are still one, `vldrive collect --relabel` reproducing them by replay, and training swapping a
clip's instruction and targets for a sibling's."""
from __future__ import annotations

import json
import os
import shutil

import numpy as np
import pytest

from dataset_helpers import cfg, root  # noqa: F401  (shared fixtures)
from apps.data import collect as collect_app
from apps.data.clips import ClipSampler
from apps.data.counterfactual import FILE, read_counterfactual
from sim.scenarios import GROUPS, make_scenario, siblings
from wire import instructions

# intersection-left seed 1 parts from straight / right at ~23 m: a 30 m route holds the branch
JUNCTION = ("intersection-left", 1, 30.0)


@pytest.mark.parametrize("name", GROUPS["intersection"] + GROUPS["roundabout"])
def test_siblings_are_the_junctions_other_routes_in_the_same_environment(name):
    sc = make_scenario(name, 3)
    sibs = siblings(sc)
    assert [s.name for s in sibs] == [n for n in GROUPS[sc.group] if n != name]
    first = sc.events[0]
    for sb in sibs:
        own = make_scenario(sb.name, 3)          # the same seed builds the same junction
        np.testing.assert_array_equal(sb.route.points, own.route.points)
        assert [tuple(map(float, z)) for z in sb.zones] == \
            [tuple(map(float, z)) for z in own.info["zones"]]
        # one route up to the branch, apart after it
        n = int(sb.s_branch)
        assert np.abs(sb.route.points[:n] - sc.route.points[:n]).max() <= 0.05
        assert np.linalg.norm(sb.route.point_at(sb.s_branch + 8.0)
                              - sc.route.point_at(sb.s_branch + 8.0)) > 1.0
        # phrased as the route's own instruction: same paraphrase, same family, its direction
        ins = instructions.get(sb.event.instruction_id())
        assert sb.event.paraphrase == first.paraphrase
        assert ins.kind == own.events[0].kind or {ins.kind, own.events[0].kind} <= {
            "intersection_straight", "keep_straight"} or \
            ins.kind.split("_")[-1] == own.events[0].kind.split("_")[-1]
        assert ins.kind.startswith("intersection_") == first.kind.startswith("intersection_")
        own.env.close()
    sc.env.close()


def test_no_siblings_off_the_junctions():
    for name in ("highway-follow", "highway-lane-left", "racetrack-follow"):
        sc = make_scenario(name, 0)
        assert siblings(sc) == []
        sc.env.close()


def test_a_cut_route_has_its_siblings_cut_alike():
    sc = make_scenario("roundabout-exit-2", 1, route_m=90.0)
    sibs = {s.name: s for s in siblings(sc)}
    assert abs(sibs["roundabout-exit-1"].s_branch - 65.0) < 1.0     # parts at exit 1
    # exit 3 parts from exit 2 beyond the cut: one route all the way
    assert abs(sibs["roundabout-exit-3"].route.length - sc.route.length) < 1.0
    assert sibs["roundabout-exit-3"].s_branch >= sc.route.length - 1.0
    sc.env.close()


@pytest.fixture(scope="module")
def collected(tmp_path_factory):
    root = tmp_path_factory.mktemp("cf")
    spec = collect_app.resolve_sensor_spec("vldrive-tiny")
    name, seed, m = JUNCTION
    s = collect_app.collect(root, name, routes=1, seed=seed, sensor_spec=spec, noise=2.0,
                            route_m=m, progress=False)
    return root, s


def _cf(root, rel):
    with open(os.path.join(root, rel, FILE)) as f:
        return json.load(f)


def test_collect_labels_each_sibling_from_the_same_state_until_the_routes_part(collected):
    root, summary = collected
    rel = collect_app.route_path(*JUNCTION[:2])
    r = summary["route_results"][0]
    d = _cf(root, rel)
    assert d["route_path"] == rel and d["scenario"] == JUNCTION[0]
    assert [a["scenario"] for a in d["alternatives"]] == ["intersection-straight",
                                                          "intersection-right"]
    assert r["alternatives"] == 2
    assert r["counterfactual_frames"] == sum(len(a["waypoints"]) for a in d["alternatives"])
    with open(os.path.join(root, rel, "measurements_all.json")) as f:
        meas = json.load(f)
    with open(os.path.join(root, rel, collect_app.ENTRIES_FILE)) as f:
        first = json.load(f)["navigation"][0]
    own = np.array([m["waypoints"] for m in meas])
    sc = make_scenario(*JUNCTION[:2], route_m=JUNCTION[2])
    for a, sb in zip(d["alternatives"], siblings(sc)):
        w = np.array(a["waypoints"])                                  # (n, 5, 2)
        n = len(w)
        # labelled while the ego is before the branch, and only then; all in the first entry
        assert 0 < n < len(meas) and n - 1 <= first["end_frame"]
        assert meas[n - 1]["s"] <= sb.s_branch + 0.5 and meas[n]["s"] > sb.s_branch - 0.5
        assert a["instruction"] == sb.event.text(0.0)
        assert a["instruction_id"] == sb.event.instruction_id()
        # far from the branch the plans agree; at the branch they go separate ways
        np.testing.assert_allclose(w[0], own[0], atol=1e-3)
        assert np.abs(w[-1, -1] - own[n - 1, -1]).max() > 1.0
    # straight and right part at different places: right later turns the other way
    xs = {a["scenario"]: np.array(a["waypoints"])[-1, -1, 0] for a in d["alternatives"]}
    assert xs["intersection-right"] > 0.5                             # the right turn: right +
    sc.env.close()


def test_relabel_replays_the_route_and_writes_the_same_labels(collected, tmp_path):
    root, _ = collected
    rel = collect_app.route_path(*JUNCTION[:2])
    copy = tmp_path / "data"
    shutil.copytree(root, copy)
    want = _cf(root, rel)
    os.remove(copy / rel / FILE)
    before = {p: (copy / rel / p).read_bytes() for p in ("measurements_all.json",
                                                         collect_app.ENTRIES_FILE)}
    from apps.cli import main
    assert main(["collect", "--out", str(copy), "--relabel", "--quiet"]) == 0
    assert _cf(copy, rel) == want
    for p, b in before.items():                                       # nothing else touched
        assert (copy / rel / p).read_bytes() == b
    # a route the replay does not reproduce is refused, naming it and the frame
    meas = json.loads((copy / rel / "measurements_all.json").read_text())
    meas[7]["steer"] += 0.01
    (copy / rel / "measurements_all.json").write_text(json.dumps(meas))
    with pytest.raises(ValueError, match=rf"{rel}: the replay does not reproduce the recorded "
                                         r"measurements \(first difference at frame 7"):
        collect_app.collect_route(str(copy), *JUNCTION[:2], noise=2.0, route_m=JUNCTION[2],
                                  labels_only=True)


def _entry(route_no, start, end, text):
    return {"route_no": route_no, "start_frame": start, "end_frame": end, "instruction": text,
            "route_path": f"r{route_no}"}


def _alts(n=40, K=5):
    w = np.arange(n * K * 2, dtype=np.float32).reshape(n, K, 2)
    return {0: [{"scenario": "x", "instruction": "Turn right.", "instruction_id": 5,
                 "waypoints": w}]}


def test_sampler_swaps_only_clips_the_labels_cover():
    entries = [_entry(0, 0, 99, "Turn left."), _entry(0, 100, 130, "Follow the road."),
               _entry(1, 0, 50, "Go straight.")]
    alts = _alts()
    s = ClipSampler(entries, {}, max_frames=20, stride=2, p_end=0.25,
                    counterfactual=alts, p_counterfactual=1.0)
    rng = np.random.default_rng(0)
    swapped = 0
    for _ in range(400):
        c = s.sample(rng)
        covered = c.route_no == 0 and c.frames[0] >= 0 and c.frames[-1] < 40 and \
            c.frames[-1] <= 99
        if c.targets is not None:
            swapped += 1
            assert covered and c.instruction == "Turn right." and c.instruction_id == 5
            assert not c.end_label
            np.testing.assert_array_equal(c.targets, alts[0][0]["waypoints"][c.frames])
        else:
            assert not covered or c.instruction != "Turn left."
            assert c.instruction_id is None
    assert swapped > 20
    # p = 0.5: about half of the covered clips
    half = ClipSampler(entries, {}, max_frames=20, stride=2, p_end=0.25,
                       counterfactual=alts, p_counterfactual=0.5)
    rng = np.random.default_rng(1)
    got = [half.sample(rng) for _ in range(2000)]
    cov = [c for c in got if c.route_no == 0 and c.frames[-1] < 40]
    share = np.mean([c.targets is not None for c in cov])
    assert 0.4 < share < 0.6, share
    # p = 0 is the sampler without labels, draw for draw
    a = ClipSampler(entries, {}, 20, 2, 0.25, counterfactual=alts, p_counterfactual=0.0)
    b = ClipSampler(entries, {}, 20, 2, 0.25)
    ra, rb = np.random.default_rng(2), np.random.default_rng(2)
    for _ in range(50):
        x, y = a.sample(ra), b.sample(rb)
        assert x.instruction == y.instruction and np.array_equal(x.frames, y.frames)


def _write_cf(root, rel, n, text="Turn right at the intersection.", iid=5, K=5):
    w = (np.arange(n * K * 2, dtype=np.float32).reshape(n, K, 2) % 7.0).round(2)
    d = {"route_path": rel, "scenario": "test", "alternatives": [
        {"scenario": "test-right", "instruction": text, "instruction_id": iid,
         "instruction_args": [], "s_branch": 1.0, "waypoints": w.tolist()}]}
    (root / rel / FILE).write_text(json.dumps(d))
    return w


def test_clip_batch_trains_the_siblings_instruction_and_targets(root, cfg, tmp_path):  # noqa: F811
    import torch

    from apps.data.frames import build_frame_store
    from apps.train import _clip_batch
    from vldrive.tokenizer import default_tokenizer
    data = tmp_path / "data"
    shutil.copytree(root, data)
    w = _write_cf(data, "routes/b", 20)
    store = build_frame_store(str(data), cfg, progress=False)
    cf = read_counterfactual(str(data), store.route_no)
    rb = store.route_no["routes/b"]
    assert list(cf) == [rb]
    entries = [{"route_no": rb, "start_frame": 0, "end_frame": 29,
                "instruction": "Turn left at the intersection.", "route_path": "routes/b"}]
    s = ClipSampler(entries, {}, 12, 2, 0.0, counterfactual=cf, p_counterfactual=1.0)
    spec = s.clip(entries[0], 15, False)
    twin = s.swap(entries[0], spec, np.random.default_rng(0))
    tok = default_tokenizer()
    C = 8

    def feats_of(sp):
        return torch.zeros(len(sp.frames), 3, C)
    K = cfg.heads.num_waypoints
    b0 = _clip_batch([spec], store, feats_of, tok, K)
    b1 = _clip_batch([twin], store, feats_of, tok, K)
    np.testing.assert_array_equal(b1["waypoints"][0].numpy(), w[spec.frames])
    np.testing.assert_array_equal(b0["waypoints"][0].numpy(),
                                  np.asarray(store.routes[rb].waypoints[spec.frames]))
    assert b1["target_valid"].all() and (b1["instruction_id"][0] == 5).all()
    assert b1["texts"][0][0][1] == tok.encode("Turn right at the intersection.")
    assert b0["texts"][0][0][1] == tok.encode("Turn left at the intersection.")
    assert torch.equal(b0["lm_frames"], b1["lm_frames"]) and torch.equal(b0["feats"], b1["feats"])
    # a clip past the labels is not swapped
    late = s.clip(entries[0], 25, False)
    assert s.swap(entries[0], late, np.random.default_rng(0)) is late


def test_training_with_counterfactual_labels(root, tmp_path):  # noqa: F811
    from apps.train import TRAIN_PRESETS, TrainConfig, train

    def tc(data, out, **kw):
        return TrainConfig(data=str(data), out=str(out),
                           **{"val_fraction": 0.5, **TRAIN_PRESETS["tiny-lm"], **kw})
    data = tmp_path / "data"
    shutil.copytree(root, data)
    enc = train(TrainConfig(data=str(data), out=str(tmp_path / "enc"),
                            **{"val_fraction": 0.5, **TRAIN_PRESETS["tiny-encoder"], "steps": 2}),
                progress=False)
    kw = dict(init=enc["out"], steps=6, val_every=6, ckpt_every=6)
    with pytest.raises(ValueError, match="counterfactual: no training route has counterfactual "
                                         "labels"):
        train(tc(data, tmp_path / "none", counterfactual=1.0, **kw), progress=False)
    with pytest.raises(ValueError, match=r"counterfactual: must be in \[0, 1\], got 1.5"):
        train(tc(data, tmp_path / "bad", counterfactual=1.5, **kw), progress=False)
    with pytest.raises(ValueError, match=r"counterfactual_decisions: needs counterfactual > 0"):
        train(tc(data, tmp_path / "bad2", counterfactual_decisions=0.2, **kw), progress=False)
    with pytest.raises(ValueError, match="decision_weight: no training route has counterfactual "
                                         "labels"):
        train(tc(data, tmp_path / "none2", decision_weight=2.0, **kw), progress=False)
    with pytest.raises(ValueError, match=r"decision_weight: must be >= 0, got -1"):
        train(tc(data, tmp_path / "bad3", decision_weight=-1.0, **kw), progress=False)
    _write_cf(data, "routes/a", 30, text="Turn right.")
    _write_cf(data, "routes/b", 30, text="Turn right.")
    plain = train(tc(data, tmp_path / "p", **kw), progress=False)
    on = train(tc(data, tmp_path / "on", counterfactual=1.0, counterfactual_decisions=0.5, **kw),
               progress=False)
    hp = json.loads((tmp_path / "p" / "history.json").read_text())["train"]
    ho = json.loads((tmp_path / "on" / "history.json").read_text())["train"]
    assert plain["out"] != on["out"]
    assert [r["loss"] for r in hp] != [r["loss"] for r in ho]       # other targets trained
    # the decision weight alone: the same draws and targets, other weights on the frames
    train(tc(data, tmp_path / "dw", decision_weight=4.0, **kw), progress=False)
    hw = json.loads((tmp_path / "dw" / "history.json").read_text())["train"]
    assert [r["waypoint"] for r in hw] != [r["waypoint"] for r in hp]
    assert [r["end"] for r in hw][0] == [r["end"] for r in hp][0]   # the first step: same clips


def test_decision_windows_are_drawn_at_their_share_and_swapped_as_any_clip():
    entries = [_entry(0, 0, 99, "Turn left."), _entry(0, 100, 130, "Follow the road."),
               _entry(1, 0, 50, "Go straight.")]
    alts = _alts(n=40)
    s = ClipSampler(entries, {}, 20, 2, 0.25, counterfactual=alts, p_counterfactual=0.5,
                    p_decision=0.3, decision_frames=10)
    rng = np.random.default_rng(3)
    got = [s.sample(rng) for _ in range(3000)]
    window = [c for c in got if c.route_no == 0 and 30 <= c.frames[-1] < 40]
    # uniform draws put ~10/100 of route 0's first entry there: the windows add 0.3 of all
    assert 0.3 < len(window) / len(got) < 0.45
    assert 0.4 < np.mean([c.targets is not None for c in window]) < 0.6
    for c in window:
        if c.targets is not None:
            np.testing.assert_array_equal(c.targets, alts[0][0]["waypoints"][c.frames])
    with pytest.raises(ValueError, match="p_decision: no entry has counterfactual labels"):
        ClipSampler(entries, {}, 20, 2, 0.25, p_decision=0.3)


def test_divergence_is_the_widest_gap_between_the_plans_that_label_a_frame(root, cfg, tmp_path):  # noqa: F811
    from apps.data.counterfactual import divergence
    from apps.data.frames import build_frame_store
    data = tmp_path / "data"
    shutil.copytree(root, data)
    store = build_frame_store(str(data), cfg, progress=False)
    rb = store.route_no["routes/b"]
    r = store.routes[rb]
    own = np.asarray(r.waypoints, np.float32)
    K = own.shape[1]
    # two alternatives: one equal to the route's plan but 1 m to the left from frame 5 on (8
    # frames labelled), one 3 m to the right on its 4 frames
    a1 = own[:8].copy()
    a1[5:, :, 1] += 1.0
    a2 = own[:4].copy()
    a2[:, :, 1] -= 3.0
    d = {"route_path": "routes/b", "scenario": "test", "alternatives": [
        {"scenario": "l", "instruction": "Turn left.", "instruction_id": 1,
         "instruction_args": [], "s_branch": 1.0, "waypoints": a1.tolist()},
        {"scenario": "r", "instruction": "Turn right.", "instruction_id": 2,
         "instruction_args": [], "s_branch": 1.0, "waypoints": a2.tolist()}]}
    (data / "routes/b" / FILE).write_text(json.dumps(d))
    cf = read_counterfactual(str(data), store.route_no)
    dv = divergence(cf, store)
    assert list(dv) == [rb] and dv[rb].shape == (r.n,)
    ok = np.asarray(r.waypoint_valid).all(axis=1)
    # |Δy| averaged over K waypoints and x / y: 3 m on y alone is 1.5 m of the loss's L1
    want = np.zeros(r.n, np.float32)
    want[:4] = 1.5                                  # a2 against own and a1 alike
    want[5:8] = np.where(ok[5:8], 0.5, 0.0)         # own vs a1 only where own is valid
    np.testing.assert_allclose(dv[rb], want, atol=1e-5)
    assert K == cfg.heads.num_waypoints


def test_clip_batch_weights_each_frame_by_its_divergence(root, cfg):  # noqa: F811
    import torch

    from apps.data.frames import build_frame_store
    from apps.train import _clip_batch
    from vldrive.tokenizer import default_tokenizer
    store = build_frame_store(str(root), cfg, progress=False)
    rb = store.route_no["routes/b"]
    entries = [{"route_no": rb, "start_frame": 0, "end_frame": 29,
                "instruction": "Turn left.", "route_path": "routes/b"}]
    s = ClipSampler(entries, {}, 12, 2, 0.0)
    spec = s.clip(entries[0], 15, False)
    d = np.linspace(0.0, 3.0, store.routes[rb].n).astype(np.float32)
    K = cfg.heads.num_waypoints

    def feats_of(sp):
        return torch.zeros(len(sp.frames), 3, 8)
    tok = default_tokenizer()
    short = s.clip(entries[0], 5, False)            # padded in the batch: weight 1 there
    b = _clip_batch([spec, short], store, feats_of, tok, K, divergence={rb: d},
                    decision_weight=2.0)
    np.testing.assert_allclose(b["frame_weight"][0].numpy(), 1.0 + 2.0 * d[spec.frames])
    pad = len(spec.frames) - len(short.frames)
    np.testing.assert_allclose(b["frame_weight"][1, pad:].numpy(), 1.0 + 2.0 * d[short.frames])
    assert (b["frame_weight"][1, :pad] == 1.0).all()
    assert _clip_batch([spec], store, feats_of, tok, K)["frame_weight"] is None
    # a route without labels weighs 1 everywhere
    b = _clip_batch([spec], store, feats_of, tok, K, divergence={rb + 1: d}, decision_weight=2.0)
    assert (b["frame_weight"] == 1.0).all()
