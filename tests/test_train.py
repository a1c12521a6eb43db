"""vldrive train on a tiny dataset in LMDrive's layout: both stages lower the loss, write loadable
checkpoints, resume where they stopped; the frame store and feature cache are exact."""
from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from dataset_helpers import cfg, root  # noqa: F401  (shared fixtures)
from vldrive.checkpoint import load_checkpoint
from apps.data.features import build_feature_cache
from apps.data.frames import build_frame_store, to_encoder_inputs
from apps.data.lmdrive import LMDriveClipDataset
from apps.train import TRAIN_PRESETS, TrainConfig, train


def _tc(root, out, recipe, **kw):
    return TrainConfig(data=str(root), out=str(out),
                       **{"val_fraction": 0.5, **TRAIN_PRESETS[recipe], **kw})


def test_frame_store_equals_the_reader(root, cfg):
    store = build_frame_store(str(root), cfg, progress=False)
    ds = LMDriveClipDataset(str(root), cfg, max_frames=40, frame_stride=1)
    item = ds[0]                                   # route a, frames 0…29
    ra = store.route_no["routes/a"]
    frames = item["frame_ids"].tolist()
    from vldrive.sensors import SensorCodec
    x = to_encoder_inputs(store.batch([(ra, f) for f in frames]), SensorCodec(cfg).lut)
    for k in ("rgb_front", "rgb_left", "rgb_right", "rgb_rear", "rgb_center", "velocity"):
        assert torch.equal(x[k], item["inputs"][k]), k
    e = cfg.encoder
    for i in range(len(frames)):                 # the store keeps the in-range points, float16
        p = item["inputs"]["lidar"][i, :int(item["inputs"]["num_points"][i])].numpy()
        inr = ((p[:, 0] >= e.lidar_x_range[0]) & (p[:, 0] < e.lidar_x_range[1])
               & (p[:, 1] >= e.lidar_y_range[0]) & (p[:, 1] < e.lidar_y_range[1]))
        got = x["lidar"][i, :int(x["num_points"][i])].numpy()
        np.testing.assert_array_equal(got, p[inr].astype(np.float16).astype(np.float32))
    np.testing.assert_allclose(np.asarray(store.routes[ra].waypoints[frames]),
                               item["waypoints"].numpy())
    # a second build reuses every route (nothing rewritten)
    mtime = (store.path + "/routes__a/front.npy")
    before = __import__("os").stat(mtime).st_mtime_ns
    build_frame_store(str(root), cfg, progress=False)
    assert __import__("os").stat(mtime).st_mtime_ns == before


def test_feature_cache_equals_the_encoder(root, cfg):
    from vldrive.sensors import SensorCodec
    from vldrive.encoder import LMDriveEncoder
    torch.manual_seed(0)
    enc = LMDriveEncoder(cfg.encoder).eval()
    store = build_frame_store(str(root), cfg, progress=False)
    lut = SensorCodec(cfg).lut
    rb = store.route_no["routes/b"]
    frames = np.arange(3, 11)
    x = to_encoder_inputs(store.batch([(rb, int(f)) for f in frames]), lut)
    with torch.no_grad():
        ref = enc(x)                                                    # (8, N, C) fp32
        with torch.autocast("cpu", dtype=torch.bfloat16):
            ref_bf = enc(x).float()
    # the eager path: exactly the encoder's output, rounded to float16
    eager = build_feature_cache(store, enc, lut, batch=7, progress=False, fast=False)
    torch.testing.assert_close(eager.clip(rb, frames), ref.half().float(), rtol=0, atol=0)
    # the fast path (the default): the same function up to float rounding (one float16 step)
    cache = build_feature_cache(store, enc, lut, batch=7, progress=False)
    assert cache.key != eager.key and cache.path != eager.path
    torch.testing.assert_close(cache.clip(rb, frames), ref, rtol=2e-3, atol=2e-4)
    # … and in bf16 no further from the fp32 features than the eager bf16 path is
    fast_bf = build_feature_cache(store, enc, lut, dtype=torch.bfloat16, batch=7, progress=False)
    err_fast = (fast_bf.clip(rb, frames) - ref).abs().max().item()
    err_eager = (ref_bf - ref).abs().max().item()
    assert 0 < err_fast <= 2 * err_eager, (err_fast, err_eager)
    with torch.no_grad():                       # other weights → another cache
        enc.velocity_fc.bias.add_(1.0)
    assert build_feature_cache(store, enc, lut, progress=False).key != cache.key
    # … and another compute dtype as well: bf16 features are not the fp32 ones
    bf = build_feature_cache(store, enc, lut, dtype=torch.bfloat16, progress=False)
    fp = build_feature_cache(store, enc, lut, progress=False)
    assert bf.key != fp.key and bf.path != fp.path


def test_encoder_stage_lowers_loss_and_resumes(root, tmp_path):
    out = tmp_path / "enc"
    res = train(_tc(root, out, "tiny-encoder"), progress=False)
    hist = json.loads((out / "history.json").read_text())
    first = np.mean([r["loss"] for r in hist["train"][:4]])
    last = np.mean([r["loss"] for r in hist["train"][-4:]])
    assert last < 0.7 * first, (first, last)
    model, tok = load_checkpoint(res["out"])
    assert model.cfg.name == "vldrive-tiny" and (out / "loss.png").stat().st_size > 1000
    # resume: 10 steps, stop, resume to 20 == 20 steps straight
    a = tmp_path / "a"
    train(_tc(root, a, "tiny-encoder"), progress=False, stop_at=10)
    assert json.loads((a / "ckpt" / "trainer.json").read_text())["step"] == 10
    train(_tc(root, a, "tiny-encoder"), progress=False)
    h_a = json.loads((a / "history.json").read_text())["train"]
    assert [r["step"] for r in h_a] == list(range(1, 21))
    np.testing.assert_allclose([r["loss"] for r in h_a], [r["loss"] for r in hist["train"]],
                               rtol=1e-4)


def test_encoder_stage_lane_loss_only_where_recorded(root, tmp_path):
    """LMDrive's own layout records no lane pose: the auxiliary term is skipped (the loss is the
    waypoint L1 alone); a route collected by `vldrive collect` records it and the loss is
    waypoint L1 + lane_weight · (lateral L1 + heading_scale · heading L1)."""
    from apps.data import collect as collect_app
    train(_tc(root, tmp_path / "no-lane", "tiny-encoder", steps=3, val_every=3),
          progress=False)
    rec = json.loads((tmp_path / "no-lane" / "history.json").read_text())["train"]
    for r in rec:
        assert r["lane_lateral_l1"] == 0.0 and r["lane_heading_l1"] == 0.0
        assert r["loss"] == pytest.approx(r["waypoint_l1"], rel=1e-6)
    data = tmp_path / "collected"
    collect_app.collect(data, "intersection-right", routes=1, seed=2,
              sensor_spec=collect_app.resolve_sensor_spec("vldrive-tiny"), noise=2.0, route_m=30.0,
              progress=False)
    train(_tc(data, tmp_path / "lane", "tiny-encoder", steps=3, val_every=3, val_fraction=0.0,
              lane_weight=0.5, heading_scale=4.0), progress=False)
    rec = json.loads((tmp_path / "lane" / "history.json").read_text())["train"]
    for r in rec:
        assert r["lane_lateral_l1"] > 0.0 and r["lane_heading_l1"] > 0.0
        want = r["waypoint_l1"] + 0.5 * (r["lane_lateral_l1"] + 4.0 * r["lane_heading_l1"])
        assert r["loss"] == pytest.approx(want, rel=1e-5)


def test_lm_stage_lowers_loss_writes_loadable_checkpoint_and_resumes(root, tmp_path):
    enc = train(_tc(root, tmp_path / "enc", "tiny-encoder", steps=4), progress=False)
    out = tmp_path / "lm"
    res = train(_tc(root, out, "tiny-lm", init=enc["out"]), progress=False)
    hist = json.loads((out / "history.json").read_text())
    first = np.mean([r["loss"] for r in hist["train"][:4]])
    last = np.mean([r["loss"] for r in hist["train"][-4:]])
    assert last < first, (first, last)
    for k in ("waypoint_l1", "end_acc", "kept_ratio", "keep_target", "end_precision",
              "end_recall", "end_fired"):
        assert k in hist["val"][-1]
    v = hist["val"][-1]
    assert v["end_fired"] >= 0 and (v["end_recall"] != v["end_recall"]        # nan: no positive
                                    or 0.0 <= v["end_recall"] <= 1.0)
    model, tok = load_checkpoint(res["out"])          # serving checkpoint: no training branch
    assert model.reconstructor is None
    e0, _ = load_checkpoint(enc["out"])                # the encoder stayed frozen
    for (k, v), (k2, v2) in zip(model.encoder.state_dict().items(),
                                e0.encoder.state_dict().items()):
        assert torch.equal(v, v2), k
    # the trained model drives a step
    st = model.new_state()
    model.set_instruction(st, tok.encode("Turn left at the next intersection."))
    from vldrive.synthetic import synthetic_sensors
    with torch.no_grad():
        r = model.step([st], model.encode(synthetic_sensors(model.cfg.encoder, 1)))[0]
    assert r.waypoints.shape == (5, 2) and torch.isfinite(r.waypoints).all()
    # resume continues from the same step with the same losses
    a = tmp_path / "lm_a"
    train(_tc(root, a, "tiny-lm", init=enc["out"]), progress=False, stop_at=10)
    train(_tc(root, a, "tiny-lm", init=enc["out"]), progress=False)
    h_a = json.loads((a / "history.json").read_text())["train"]
    assert [r["step"] for r in h_a] == list(range(1, 21))
    np.testing.assert_allclose([r["loss"] for r in h_a], [r["loss"] for r in hist["train"]],
                               rtol=1e-3, atol=1e-5)


def test_lm_stage_fork_continues_the_parent_with_its_own_draws(root, tmp_path):
    """``fork_from``: another run's step-10 trainer checkpoint continued to step 20 — its
    weights, optimizer, step, history and LR schedule, with this run's seed for every draw
    after it. Forks with one seed are identical (one of them stopped at 15 and resumed from its
    own checkpoint); with another seed they differ; the parent's checkpoint is left as it was."""
    from safetensors.torch import load_file
    enc = train(_tc(root, tmp_path / "enc", "tiny-encoder", steps=4), progress=False)
    parent = tmp_path / "parent"
    train(_tc(root, parent, "tiny-lm", init=enc["out"], stop_at=10), progress=False)
    ck = parent / "ckpt"
    assert not (parent / "model").exists()            # stopped: no serving checkpoint yet
    before = {f.name: f.read_bytes() for f in ck.iterdir()}
    meta = json.loads((ck / "trainer.json").read_text())
    assert meta["step"] == 10
    straight = tmp_path / "straight"                  # the parent run left to go on
    train(_tc(root, straight, "tiny-lm", init=enc["out"]), progress=False)
    h_s = json.loads((straight / "history.json").read_text())["train"]
    hist, weights = {}, {}
    for name, seed, stop in (("a", 5, 0), ("b", 5, 15), ("c", 6, 0)):
        out = tmp_path / name
        train(_tc(root, out, "tiny-lm", fork_from=str(ck), seed=seed, stop_at=stop),
              progress=False)
        if stop:
            assert json.loads((out / "ckpt" / "trainer.json").read_text())["step"] == stop
            train(_tc(root, out, "tiny-lm", fork_from=str(ck), seed=seed), progress=False)
        hist[name] = json.loads((out / "history.json").read_text())["train"]
        weights[name] = load_file(str(out / "model" / "model.safetensors"))
    assert {f.name: f.read_bytes() for f in ck.iterdir()} == before
    for name, h in hist.items():
        assert [r["step"] for r in h] == list(range(1, 21)), name
        assert h[:10] == meta["history"]["train"], name          # the parent's first 10 steps
        assert [r["lr"] for r in h] == [r["lr"] for r in h_s], name   # the parent's schedule
        assert h[10]["loss"] != h_s[10]["loss"], name             # but the fork's own draws
    # resuming repeats a run up to float rounding (as test_lm_stage_…_and_resumes allows)
    loss = {n: np.array([r["loss"] for r in h]) for n, h in hist.items()}
    np.testing.assert_allclose(loss["a"], loss["b"], rtol=1e-3, atol=1e-5)

    def gap(x, y):
        return max((x[k].double() - y[k].double()).abs().max().item() for k in x)
    assert gap(weights["a"], weights["c"]) > 10 * gap(weights["a"], weights["b"])
    assert np.abs(loss["a"][10:] - loss["c"][10:]).max() > 10 * (
        np.abs(loss["a"] - loss["b"]).max() + 1e-6)
    # the forks average into one model (vldrive average checks they share one config)
    from apps.average import average_checkpoints
    average_checkpoints([str(tmp_path / n / "model") for n in "ac"], str(tmp_path / "soup"))
    soup = load_file(str(tmp_path / "soup" / "model.safetensors"))
    k = next(k for k in soup if soup[k].is_floating_point() and
             not torch.equal(weights["a"][k], weights["c"][k]))
    torch.testing.assert_close(soup[k], (weights["a"][k].double() + weights["c"][k].double())
                               .div(2).to(soup[k].dtype))


def test_weight_average_follows_its_formula_against_a_float64_reference():
    """``apps.ema.WeightAverage``: shadow_{n+1} = d_n·shadow_n + (1 − d_n)·w, with
    d_n = min(decay, (1 + n) / (10 + n)), from the weights it started with; frozen and
    non-float parameters are not averaged; ``swapped_in`` restores the weights exactly."""
    from apps.ema import WeightAverage
    torch.manual_seed(0)
    lin = torch.nn.Linear(5, 3)
    frozen = torch.nn.Parameter(torch.randn(4), requires_grad=False)
    named = list(lin.named_parameters()) + [("frozen", frozen)]
    avg = WeightAverage(named, 0.95)
    assert set(avg.shadow) == {"weight", "bias"}
    ref = {n: p.detach().double().clone() for n, p in lin.named_parameters()}
    for n in range(40):
        with torch.no_grad():
            for p in lin.parameters():
                p.add_(torch.randn_like(p))
        d = min(0.95, (1 + n) / (10 + n))
        assert avg.rate() == d
        avg.update()
        for k, p in lin.named_parameters():
            ref[k] = d * ref[k] + (1 - d) * p.detach().double()
    for k in ref:
        torch.testing.assert_close(avg.shadow[k].double(), ref[k], rtol=1e-5, atol=1e-5)
    trained = {k: p.detach().clone() for k, p in lin.named_parameters()}
    with avg.swapped_in():
        assert torch.equal(lin.weight, avg.shadow["weight"])
    assert all(torch.equal(p, trained[k]) for k, p in lin.named_parameters())
    # saved and loaded through safetensors-shaped tensors and JSON
    back = WeightAverage.from_state(named, 0.95, avg.state_tensors(), avg.state_meta())
    assert back.updates == 40 and all(torch.equal(back.shadow[k], avg.shadow[k]) for k in ref)
    with pytest.raises(ValueError, match="^ema: the saved average lacks 1 trained"):
        WeightAverage(named, 0.95, shadow={"weight": avg.shadow["weight"]})
    with pytest.raises(ValueError, match=r"^ema: the decay must be in \(0, 1\), got 1.0"):
        WeightAverage(named, 1.0)


def test_lm_stage_weight_average_leaves_the_training_as_it_was(root, tmp_path):
    """``ema``: the weights trained are those of the same run without it (bit for bit, and
    every step's loss); OUT/model is the average, OUT/model-raw the trained weights;
    validation reports both; a run stopped and resumed carries the average on, and its
    last update is the formula applied to the checkpoint's average and the final weights."""
    from safetensors.torch import load_file
    enc = train(_tc(root, tmp_path / "enc", "tiny-encoder", steps=4), progress=False)
    plain = train(_tc(root, tmp_path / "plain", "tiny-lm", init=enc["out"]), progress=False)
    avg = train(_tc(root, tmp_path / "avg", "tiny-lm", init=enc["out"], ema=0.9),
                progress=False)
    assert "raw" not in plain and avg["raw"] == str(tmp_path / "avg" / "model-raw")
    w_plain = load_file(str(tmp_path / "plain" / "model" / "model.safetensors"))
    w_raw = load_file(str(tmp_path / "avg" / "model-raw" / "model.safetensors"))
    w_avg = load_file(str(tmp_path / "avg" / "model" / "model.safetensors"))
    assert w_raw.keys() == w_plain.keys() == w_avg.keys()
    assert all(torch.equal(w_raw[k], w_plain[k]) for k in w_plain)
    h_plain = json.loads((tmp_path / "plain" / "history.json").read_text())
    h_avg = json.loads((tmp_path / "avg" / "history.json").read_text())
    assert [r["loss"] for r in h_avg["train"]] == [r["loss"] for r in h_plain["train"]]
    # trained (LM-side) weights are averaged, the frozen encoder is the same in both
    moved = [k for k in w_avg if not torch.equal(w_avg[k], w_raw[k])]
    assert moved and not any(k.startswith("encoder.") for k in moved)
    for v, vp in zip(h_avg["val"], h_plain["val"]):
        assert {k: x for k, x in v.items() if k != "ema"} == vp
        assert v["ema"]["waypoint_l1"] != v["waypoint_l1"]
    meta = json.loads((tmp_path / "avg" / "model" / "config.json").read_text())
    assert json.dumps(meta).count('"ema_updates": 20') == 1
    assert load_checkpoint(str(tmp_path / "avg" / "model"))[0] is not None   # it serves
    # stopped at 19 and resumed: the checkpoint carries the average, updated once more
    out = tmp_path / "resumed"
    train(_tc(root, out, "tiny-lm", init=enc["out"], ema=0.9, stop_at=19), progress=False)
    ck = out / "ckpt"
    assert json.loads((ck / "trainer.json").read_text())["ema"] == {"decay": 0.9, "updates": 19}
    shadow = {k[4:]: v for k, v in load_file(str(ck / "trainer.safetensors")).items()
              if k.startswith("ema/")}
    train(_tc(root, out, "tiny-lm", init=enc["out"], ema=0.9), progress=False)
    r_raw = load_file(str(out / "model-raw" / "model.safetensors"))
    r_avg = load_file(str(out / "model" / "model.safetensors"))
    d = min(0.9, 20 / 29)
    # the reconstruction branch trains (and is averaged) but is not served
    assert {k for k in shadow if k not in r_avg} and all(
        k.startswith("reconstructor.") for k in shadow if k not in r_avg)
    for k, s in ((k, s) for k, s in shadow.items() if k in r_avg):
        torch.testing.assert_close(r_avg[k].float(), (d * s + (1 - d) * r_raw[k].float()),
                                   rtol=1e-6, atol=1e-6)


def test_fork_from_refuses_what_it_cannot_continue(root, tmp_path):
    enc = train(_tc(root, tmp_path / "enc", "tiny-encoder", steps=4, stop_at=2), progress=False)
    ck = tmp_path / "enc" / "ckpt"
    with pytest.raises(ValueError, match="^fork_from: the fork's weights are its parent's"):
        _tc(root, tmp_path / "f", "tiny-encoder", fork_from=str(ck), init=str(ck)).validate()
    with pytest.raises(ValueError, match=r"^fork_from: .* is not a trainer checkpoint"):
        _tc(root, tmp_path / "f", "tiny-encoder", fork_from=str(tmp_path)).validate()
    with pytest.raises(ValueError, match="^fork_from: the checkpoint is of stage 'encoder', "
                                         "this run is 'lm'"):
        _tc(root, tmp_path / "f", "tiny-lm", fork_from=str(ck)).validate()
    with pytest.raises(ValueError, match="^fork_from: the checkpoint is at step 2, nothing "
                                         "left to train with steps 2"):
        _tc(root, tmp_path / "f", "tiny-encoder", fork_from=str(ck), steps=2).validate()
    with pytest.raises(ValueError, match="^stop_at: must be >= 0, got -1"):
        _tc(root, tmp_path / "f", "tiny-encoder", stop_at=-1).validate()
    with pytest.raises(ValueError, match=r"^ema: must be in \[0, 1\) \(0: no average\), got 1.0"):
        _tc(root, tmp_path / "f", "tiny-encoder", ema=1.0).validate()
    assert enc["interrupted"] and not (tmp_path / "f").exists()


def test_bf16_by_default_only_where_the_cpu_computes_it(root, tmp_path, monkeypatch):
    """Unset, the autocast follows the CPU (bf16 emulated on AVX2-only CPUs is ~90x slower
    than fp32); --bf16 / --no-bf16 win either way, and the config records what ran."""
    import argparse

    import vldrive.precision as precision
    from apps.train import add_arguments, config_from_args

    p = argparse.ArgumentParser()
    add_arguments(p)

    def cfg_of(*flags):
        return config_from_args(p.parse_args(["--data", str(root), "--out", str(tmp_path),
                                              "--recipe", "tiny-lm", *flags]))

    for native in (True, False):
        monkeypatch.setattr(precision, "native_bf16", lambda: native)
        assert TrainConfig(data=str(root)).validate().bf16 is native
        assert cfg_of().bf16 is native
        assert cfg_of("--bf16").bf16 is True
        assert cfg_of("--no-bf16").bf16 is False
    assert TrainConfig(data=str(root)).bf16 is None      # settled by validate(), not before


def test_bad_config_names_the_field(root, tmp_path):
    with pytest.raises(ValueError, match="^stage: must be"):
        TrainConfig(data=str(root), stage="both").validate()
    with pytest.raises(ValueError, match="^steps: must be >= 1"):
        TrainConfig(data=str(root), steps=0).validate()
    with pytest.raises(ValueError, match="^data: a dataset directory is required"):
        TrainConfig().validate()
    with pytest.raises(ValueError, match=r"^lane_weight: must be >= 0, got -1\.0"):
        TrainConfig(data=str(root), lane_weight=-1.0).validate()
    with pytest.raises(ValueError, match=r"^ablate: unknown ablation 'qformer'"):
        TrainConfig(data=str(root), ablate="ccdp,qformer").validate()


def test_lm_stage_ablation_and_end_weight_reach_the_exported_model(root, tmp_path):
    """`--ablate ccdp,mefa --end-pos-weight 5 --lm-frame-stride 3`: trained as the ablated
    model (every token kept, no reconstruction branch), exported with all three in its config,
    and it serves."""
    enc = train(_tc(root, tmp_path / "enc", "tiny-encoder", steps=2), progress=False)
    res = train(_tc(root, tmp_path / "lm", "tiny-lm", init=enc["out"], steps=4, val_every=4,
                    ckpt_every=4, ablate="ccdp,mefa", end_pos_weight=5.0, lm_frame_stride=3),
                progress=False)
    v = json.loads((tmp_path / "lm" / "history.json").read_text())["val"][-1]
    assert v["kept_ratio"] == 1.0
    model, tok = load_checkpoint(res["out"])
    c = model.cfg
    assert (c.pruning.enabled, c.mefa.enabled, c.loss.end_pos_weight) == (False, False, 5.0)
    assert c.lm_frame_stride == 3
    st = model.new_state()
    assert st.lm_frame_stride == 3                    # what a served session defaults to
    model.set_instruction(st, tok.encode("Turn left at the next intersection."))
    from vldrive.synthetic import synthetic_sensors
    with torch.no_grad():
        r = model.step([st], model.encode(synthetic_sensors(c.encoder, 1)))[0]
    assert r.kept_tokens == c.encoder.n_tokens and torch.isfinite(r.waypoints).all()


def test_parked_frames_are_only_the_ones_that_never_move_again():
    from apps.train import parked_frames
    # stand (waiting) 0-4, drive 5-9, stand 10-14 (the route's end)
    speed = np.array([0.0] * 5 + [5.0] * 5 + [0.1] * 5)
    frames = np.arange(15)
    still_wp = np.zeros((15, 5, 2))
    got = parked_frames(speed, frames, still_wp)
    assert got.tolist() == [False] * 10 + [True] * 5
    # a standing frame whose targets move (the expert is about to go) is not still at all
    moving_wp = still_wp.copy()
    moving_wp[12, -1, 1] = -3.0
    assert parked_frames(speed, frames, moving_wp)[12] == False  # noqa: E712
    # a clip's sub-range answers for its own frames, against the whole route's future
    assert parked_frames(speed, np.arange(3, 12), still_wp[3:12]).tolist() == \
        [False] * 7 + [True] * 2


def test_wait_keep_keeps_that_share_of_the_waiting_frames_only():
    from apps.train import dropped_still_frames
    # wait 0-399 (moves on later), drive 400-499, parked 500-899 (never moves again)
    speed = np.array([0.0] * 400 + [5.0] * 100 + [0.1] * 400)
    frames = np.arange(900)
    wp = np.zeros((900, 5, 2))
    wp[400:500, -1, 1] = -3.0                       # driving: targets ahead
    rng = np.random.default_rng(0)
    for keep, lo, hi in ((1.0, 400, 400), (0.0, 0, 0), (0.25, 60, 140)):
        d = dropped_still_frames(speed, frames, wp, 1.0, True, keep, rng)
        kept_waits = int((~d[:400]).sum())
        assert lo <= kept_waits <= hi, (keep, kept_waits)
        assert not d[400:500].any() and d[500:].all()      # driving kept, parked dropped
    # without keep_waiting every still frame goes, whatever wait_keep says
    d = dropped_still_frames(speed, frames, wp, 1.0, False, 0.25, rng)
    assert d[:400].all() and d[500:].all() and not d[400:500].any()


def test_lm_stage_instruction_head_learns_resumes_and_stays_out_of_the_export(root, tmp_path):
    """`--instruction-weight 1`: the auxiliary instruction read-back is trained (its loss
    falls, validation reports its accuracy), is checkpointed and resumed with the rest, and
    the exported serving checkpoint is exactly the model without it."""
    enc = train(_tc(root, tmp_path / "enc", "tiny-encoder", steps=2), progress=False)
    kw = dict(init=enc["out"], steps=16, val_every=8, ckpt_every=8, instruction_weight=1.0)
    res = train(_tc(root, tmp_path / "lm", "tiny-lm", **kw), progress=False)
    hist = json.loads((tmp_path / "lm" / "history.json").read_text())
    ins = [r["instruction"] for r in hist["train"]]
    assert np.mean(ins[-4:]) < np.mean(ins[:4]) < 4.5          # from ~ln(65)
    assert 0.0 <= hist["val"][-1]["instruction_acc"] <= 1.0
    model, _ = load_checkpoint(res["out"])
    plain = train(_tc(root, tmp_path / "lm0", "tiny-lm", init=enc["out"], steps=1,
                      val_every=1, ckpt_every=1), progress=False)
    ref, _ = load_checkpoint(plain["out"])
    assert set(model.state_dict()) == set(ref.state_dict())      # no head in the export
    a = tmp_path / "lm_a"
    train(_tc(root, a, "tiny-lm", **kw), progress=False, stop_at=8)
    train(_tc(root, a, "tiny-lm", **kw), progress=False)
    h_a = json.loads((a / "history.json").read_text())["train"]
    np.testing.assert_allclose([r["loss"] for r in h_a], [r["loss"] for r in hist["train"]],
                               rtol=1e-3, atol=1e-5)


def test_routes_option_trains_on_exactly_the_matching_routes(root, tmp_path):
    """--routes REGEX: the run on route a alone is the run on a dataset that holds only route a
    (same draws, same losses); a pattern that matches nothing, or is not a regex, is refused by
    name before any step."""
    import shutil
    only_a = tmp_path / "only-a"
    shutil.copytree(root, only_a, ignore=shutil.ignore_patterns(".vldrive"))
    (only_a / "dataset_index.txt").write_text(
        "".join(l + "\n" for l in (root / "dataset_index.txt").read_text().splitlines()
                if l.startswith("routes/a ")))
    nav = (root / "navigation_instruction_list.txt").read_text().splitlines()
    (only_a / "navigation_instruction_list.txt").write_text(
        "".join(l + "\n" for l in nav if '"routes/a"' in l))
    kw = dict(steps=4, val_every=4, val_fraction=0.0)
    filtered = train(_tc(root, tmp_path / "filtered", "tiny-encoder", routes=r"routes/a", **kw),
                     progress=False)
    alone = train(_tc(only_a, tmp_path / "alone", "tiny-encoder", **kw), progress=False)
    every = train(_tc(root, tmp_path / "every", "tiny-encoder", **kw), progress=False)
    assert filtered["routes"] == {"train": 1, "val": 0} and every["routes"]["train"] == 2
    loss = {n: [r["loss"] for r in json.loads((tmp_path / n / "history.json").read_text())["train"]]
            for n in ("filtered", "alone", "every")}
    np.testing.assert_allclose(loss["filtered"], loss["alone"], rtol=1e-6)
    assert not np.allclose(loss["filtered"], loss["every"], rtol=1e-3)
    with pytest.raises(ValueError, match=r"^routes: 'routes/c' matches none of the dataset's 2 "):
        train(_tc(root, tmp_path / "none", "tiny-encoder", routes="routes/c", **kw),
              progress=False)
    assert not (tmp_path / "none" / "history.json").exists()
    with pytest.raises(ValueError, match=r"^routes: not a regular expression"):
        TrainConfig(data=str(root), routes="routes/(a").validate()


def test_sample_weights_reweight_the_draws_of_both_stages(root, tmp_path):
    """--sample-weights "routes/b=3": route b's share of the draws is 3u / (3u + 1 − u) for its
    unweighted share u, in the encoder stage (frames) and the LM stage (clips); the draws, and
    so the losses, differ from the unweighted run's; a weight of 1 still reports the share of
    the routes it names; bad specs are refused by name."""
    kw = dict(steps=4, val_every=4, val_fraction=0.0)
    for recipe, init in (("tiny-encoder", None), ("tiny-lm", "enc")):
        extra = {} if init is None else {"init": str(tmp_path / "enc" / "model")}
        w = train(_tc(root, tmp_path / f"{recipe}-w", recipe, sample_weights="routes/b=3",
                      **kw, **extra), progress=False)
        plain = train(_tc(root, tmp_path / ("enc" if init is None else f"{recipe}-plain"),
                          recipe, **kw, **extra), progress=False)
        u = w["mix_share"]["unweighted"]
        assert 0.0 < u < 1.0 and plain["mix_share"] is None
        assert w["mix_share"]["weighted"] == pytest.approx(3 * u / (3 * u + 1 - u), abs=1e-3)
        loss = {n: [r["loss"] for r in json.loads((tmp_path / n / "history.json").read_text())
                    ["train"]]
                for n in (f"{recipe}-w", "enc" if init is None else f"{recipe}-plain")}
        assert not np.allclose(*loss.values(), rtol=1e-4), recipe
    # weight 1 names route b without reweighting it: its share is reported, and unchanged
    one = train(_tc(root, tmp_path / "lm-w1", "tiny-lm", sample_weights="routes/b=1",
                    init=str(tmp_path / "enc" / "model"), **kw), progress=False)
    assert 0.0 < one["mix_share"]["unweighted"] < 1.0
    assert one["mix_share"]["weighted"] == pytest.approx(one["mix_share"]["unweighted"], abs=1e-6)
    for bad in ("routes/b", "routes/b=0", "routes/b=-1", "routes/b=x", "(=2", "=2"):
        with pytest.raises(ValueError, match=r"^sample_weights: "):
            TrainConfig(data=str(root), sample_weights=bad).validate()
