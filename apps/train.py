"""`vldrive train`: train VLDrive on LMDrive-layout data (ours from `vldrive collect`, or LMDrive's).

Two stages, as the paper's model is built (LMDrive's encoder pre-trained, then frozen):

* ``--stage encoder`` — per-frame encoder pre-training: encoder + a command-conditioned
  waypoint head (``apps.pretrain_head``), L1 to the waypoint targets, on random frames.
* ``--stage lm`` — the VLDrive objective on clips (``apps.data.clips``):
  L1(waypoints) + 0.2·CE(end) + λ1·L_prun + λ2·L_rec (``vldrive.losses``), training CCDP, MEFA,
  the LM and the heads. The encoder is frozen by default and read from the on-disk feature
  cache (``apps.data.features``); ``--train-encoder`` trains it too, end to end (each clip
  frame re-encoded every step: much slower).

Both: AdamW, linear warm-up then cosine decay to ``min_lr_ratio``, gradient-norm clipping,
optional bf16 autocast, a seed for everything, a validation split by route with open-loop
metrics (waypoint L1 in metres; end-flag accuracy and the kept-token ratio vs R for ``lm``),
a progress bar, ``loss.png`` and ``history.json``, a checkpoint every ``--ckpt-every`` steps in
``OUT/ckpt`` (model + optimizer + sampler RNG, all safetensors/JSON), resumed from when the run
starts again, and the serving checkpoint ``OUT/model`` at the end (``--export DIR`` copies it
there too). ``--stop-at N`` stops after step N with that checkpoint written; ``--fork-from
RUN/ckpt`` continues another run's checkpoint (weights, optimizer, step, schedule) with this
run's ``--seed`` for every draw after it: forks of one part-trained run, e.g. for a model soup
(``vldrive average``). ``--ema DECAY`` keeps an exponential moving average of the trained
weights (``apps.ema``): ``OUT/model`` is then the average, ``OUT/model-raw`` the weights as trained.
The frame store (every frame decoded once) is built next to the data on first use.

Threads: training owns the machine: ``--threads`` defaults to every core.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import re
import shutil
import sys
import time
from dataclasses import dataclass

__all__ = ["TrainConfig", "TRAIN_PRESETS", "train", "add_arguments", "run"]


@dataclass
class TrainConfig:
    data: str = ""                     # dataset root (LMDrive layout)
    out: str = "runs/train"
    stage: str = "lm"                  # "encoder" | "lm"
    preset: str = "vldrive-mini"       # model config when not starting from --init
    init: str | None = None            # checkpoint directory to start from
    # another run's trainer checkpoint (RUN/ckpt) to continue: its weights, optimizer state,
    # training-only head, step and history, with the LR schedule of this run's --steps — but
    # this run's seed for the sampler and torch RNGs from there on (a fork). Several forks of
    # one part-trained run differ only in their draws after the fork, which is what a model
    # soup of them needs (runs from different initial LMs do not average: soup3_short.md)
    fork_from: str | None = None
    stop_at: int = 0                   # stop after this step, trainer checkpoint written (0: no)
    # decay of an exponential moving average of the trained weights (apps.ema; 0: none). With
    # it OUT/model holds the average and OUT/model-raw the weights as trained, validation
    # reports both, and the trainer checkpoint keeps the average (a resumed or forked run
    # without one starts it from its weights there). The trained weights are those of the
    # same run without it, bit for bit
    ema: float = 0.0
    train_encoder: bool = False        # stage lm: train the encoder too (no feature cache)
    # stage lm: the feature cache encodes through the encoder's inference fast path (what the
    # server runs; ×1.3–2.0 a frame); --no-fast-features the eager encoder, as every run before
    # it did (the bf16 roundings differ, so the two caches are kept apart)
    fast_features: bool = True
    steps: int = 1000
    batch: int = 8
    lr: float = 1e-3
    min_lr_ratio: float = 0.05
    warmup: int = 50
    weight_decay: float = 0.01
    grad_clip: float = 1.0
    # autocast matmuls/convs to bf16. None: where this CPU computes bf16 natively (AMX,
    # AVX512-BF16: 4–6× faster than fp32), fp32 where it does not (AVX2 only: bf16 is emulated
    # there, a training step 9–15× slower; bench/results/precision.md). validate() settles it, so trainer.json and the
    # exported metadata say which one ran
    bf16: bool | None = None
    seed: int = 0
    val_fraction: float = 0.1          # routes held out for validation (by name hash)
    val_every: int = 200
    val_items: int = 256               # frames (encoder) or clips (lm) in the validation set
    ckpt_every: int = 500
    clip_frames: int = 80              # sensor frames per clip (40 LM frames at stride 2)
    lm_frame_stride: int = 0           # set the model's LM frame stride (0: keep the config's):
                                       # the window then spans frame_window × stride frames
    frame_window: int = 0              # set the model's LM frame window (0: keep the config's);
                                       # a model should not serve more LM frames than it saw
    p_end: float = 0.25
    end_pos_weight: float = 0.0        # set the model's loss.end_pos_weight (0: keep the config's)
    # paper Table 3 ablations applied to the model (vldrive.config.ABLATIONS, comma-separated:
    # "ccdp" all tokens kept, "mefa" no memory bank / TE, "ddia" plain causal attention)
    ablate: str = ""
    # Drop this share of the "standing still" frames (speed < 0.3 m/s and a target that stays
    # within 1 m) from the waypoint loss: with keep_waiting only the PARKED ones (the car never
    # moves again on its route), so the frames where the expert waits for a car and then goes
    # on are learned; without it all of them (an L1 fit, a median, of the expert's waits at a
    # stop line learns "stay stopped"). Measured (issue 14): keep_waiting in mini-lm made the
    # car stop at the roundabout's entry and never go on (blocked on every exit-1 route).
    still_drop: float = 0.0
    keep_waiting: bool = False
    # with keep_waiting: the share of the waiting frames kept (at random, per clip). An L1 fit
    # is a (weighted) median, so keeping a share w of the waits predicts "wait" only where the
    # expert's waits outnumber its goes 1/w to 1 on inputs alike: a decision threshold
    wait_keep: float = 1.0
    # LM stage: weight of an auxiliary cross-entropy that reads the instruction in force (its
    # id) back from every LM frame's last hidden state (apps.pretrain_head.InstructionHead,
    # training only): the roundabout's "first / second / third exit" is otherwise not learned
    instruction_weight: float = 0.0
    # Encoder stage: weight of the auxiliary lane-pose loss, L1 on [lateral offset (m),
    # heading_scale · heading error (rad)] (frames whose dataset records no pose are skipped)
    lane_weight: float = 0.5
    heading_scale: float = 5.0
    # train (and validate) on these routes only: a regular expression matched in full against
    # each route's directory as dataset_index.txt names it (e.g. "roundabout-exit-2/seed00003");
    # "" every route. The frame store and feature cache still cover the whole dataset, so one
    # dataset serves stages trained on different mixes (e.g. an encoder on an older mix)
    routes: str = ""
    # the training mix: "REGEX=W[,REGEX=W…]", each route (its directory, matched in full as for
    # `routes`) drawn W times as often as otherwise — the first pattern it matches; 1 for none
    # (frames in the encoder stage, clips in the LM stage; validation stays unweighted). E.g.
    # "intersection-.*=2" gives intersections back the share of the clips they had before the
    # roundabout and racetrack routes were added
    sample_weights: str = ""
    # LM stage: the share of the eligible clips (a junction route's first instruction, ending
    # before the route parts from a sibling) given a sibling's instruction and the expert's
    # plan for it from the same state instead (apps.data.counterfactual; needs the dataset's
    # counterfactual.json files: `vldrive collect --relabel`). 0: off, the draws of a run
    # without it
    counterfactual: float = 0.0
    # LM stage, with counterfactual: this share of the clips is drawn to end in a decision
    # window instead (the last 20 frames before a junction route parts from a sibling), half
    # of them (p = counterfactual) then swapped: in uniform draws those frames are ~2 % of the
    # clips, and the L1 there is what tells "leave at exit 1" from "stay on the ring"
    counterfactual_decisions: float = 0.0
    # LM stage: weight each LM frame's waypoint L1 by 1 + decision_weight · d, d (m) how far
    # apart the plans for the route's instructions lie at that frame (the counterfactual labels:
    # apps.data.counterfactual.divergence; 0 off the junction routes and far from the branch).
    # Uniform draws already cover those frames (~11 % of them have d > 0.5 m), but their L1 gap
    # between leaving and staying is a small share of the batch's loss; 2 puts ~36 % of the
    # weight there. The loss is normalised by the weights, so its scale stays an L1's
    decision_weight: float = 0.0
    workers: int = 2                   # frame-store decoding processes
    threads: int = 0                   # torch threads (0: every core)

    def validate(self) -> "TrainConfig":
        if not self.data:
            raise ValueError("data: a dataset directory is required")
        if self.stage not in ("encoder", "lm"):
            raise ValueError(f"stage: must be 'encoder' or 'lm', got {self.stage!r}")
        for name in ("steps", "batch", "val_every", "ckpt_every", "val_items", "clip_frames",
                     "workers"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name}: must be >= 1, got {getattr(self, name)}")
        from vldrive.config import ABLATIONS
        for n in (x.strip() for x in self.ablate.split(",")):
            if n and n not in ABLATIONS:
                raise ValueError(f"ablate: unknown ablation {n!r}; choose from "
                                 f"{', '.join(sorted(ABLATIONS))}")
        if not 0.0 <= self.val_fraction < 1.0:
            raise ValueError(f"val_fraction: must be in [0, 1), got {self.val_fraction}")
        if self.lr <= 0:
            raise ValueError(f"lr: must be > 0, got {self.lr}")
        if self.stop_at < 0:
            raise ValueError(f"stop_at: must be >= 0, got {self.stop_at}")
        if not 0.0 <= self.ema < 1.0:
            raise ValueError(f"ema: must be in [0, 1) (0: no average), got {self.ema}")
        if self.fork_from:
            if self.init:
                raise ValueError("fork_from: the fork's weights are its parent's; do not give "
                                 "init as well")
            meta = os.path.join(self.fork_from, "trainer.json")
            if not os.path.isfile(meta):
                raise ValueError(f"fork_from: {self.fork_from} is not a trainer checkpoint "
                                 "(no trainer.json; a run's OUT/ckpt is one)")
            with open(meta) as f:
                parent = json.load(f)
            if parent["config"].get("stage") != self.stage:
                raise ValueError(f"fork_from: the checkpoint is of stage "
                                 f"{parent['config'].get('stage')!r}, this run is {self.stage!r}")
            if int(parent["step"]) >= self.steps:
                raise ValueError(f"fork_from: the checkpoint is at step {parent['step']}, "
                                 f"nothing left to train with steps {self.steps}")
        if self.bf16 is None:
            from vldrive.precision import native_bf16
            self.bf16 = native_bf16()
        parse_sample_weights(self.sample_weights)
        try:
            re.compile(self.routes)
        except re.error as e:
            raise ValueError(f"routes: not a regular expression ({e}): {self.routes!r}") from None
        for name in ("counterfactual", "counterfactual_decisions"):
            if not 0.0 <= float(getattr(self, name)) <= 1.0:
                raise ValueError(f"{name}: must be in [0, 1], got {getattr(self, name)}")
        if self.counterfactual_decisions > 0 and self.counterfactual <= 0:
            raise ValueError("counterfactual_decisions: needs counterfactual > 0")
        if not 0.0 <= self.wait_keep <= 1.0:
            raise ValueError(f"wait_keep: must be in [0, 1], got {self.wait_keep}")
        for name in ("lane_weight", "heading_scale", "end_pos_weight", "instruction_weight",
                     "decision_weight"):
            if float(getattr(self, name)) < 0:
                raise ValueError(f"{name}: must be >= 0, got {getattr(self, name)}")
        return self


# Named recipes; `make model` runs "mini-encoder" then "mini-lm" (see Makefile).
TRAIN_PRESETS: dict[str, dict] = {
    "mini-encoder": dict(stage="encoder", preset="vldrive-mini", steps=1200, batch=32, lr=2e-3,
                         warmup=40, val_every=200, ckpt_every=200, val_items=384),
    # 25 LM frames per clip (150 sensor frames at vldrive-mini's LM-frame stride 6: 15 s) over
    # a served window of 20, so the last LM frames of a long clip are predicted after eviction,
    # as served (40 LM frames doubled the step time); the end flag's positives (~1 % of LM
    # frames) weighted 10×
    "mini-lm": dict(stage="lm", steps=900, batch=8, lr=1e-3, warmup=50, val_every=150,
                    ckpt_every=150, val_items=96, clip_frames=150, frame_window=20,
                    still_drop=1.0, end_pos_weight=10.0),
    # for tests and smoke runs
    # (one thread: tiny ops on two threads stall when another process is busy)
    "tiny-encoder": dict(stage="encoder", preset="vldrive-tiny", steps=20, batch=4, lr=3e-3,
                         warmup=2, val_every=10, ckpt_every=10, val_items=8, workers=1,
                         threads=1),
    "tiny-lm": dict(stage="lm", preset="vldrive-tiny", steps=20, batch=2, lr=3e-3, warmup=2,
                    val_every=10, ckpt_every=10, val_items=4, clip_frames=16, workers=1,
                    threads=1),
}


def _is_val(route: str, fraction: float) -> bool:
    h = int(hashlib.sha1(route.encode()).hexdigest()[:8], 16)
    return (h % 10000) < fraction * 10000


def parse_sample_weights(spec: str) -> list[tuple["re.Pattern", float]]:
    """"REGEX=W,…" → [(compiled REGEX, W)]; a bad pattern or weight is a ValueError naming
    ``sample_weights``."""
    out = []
    for part in (p.strip() for p in spec.split(",")):
        if not part:
            continue
        pat, eq, w = part.rpartition("=")
        try:
            weight = float(w)
        except ValueError:
            weight = float("nan")
        if not eq or not pat or not weight > 0 or weight == float("inf"):
            raise ValueError(f"sample_weights: {part!r} is not REGEX=W with a weight W > 0")
        try:
            out.append((re.compile(pat), weight))
        except re.error as e:
            raise ValueError(f"sample_weights: not a regular expression ({e}): {pat!r}") from None
    return out


def route_weights(store, spec: str) -> "np.ndarray | None":
    """(n_routes,) the sampling weight of each of the store's routes under ``spec``
    (parse_sample_weights); None for "" (uniform, and the draws of a run without weights)."""
    import numpy as np
    rules = parse_sample_weights(spec)
    if not rules:
        return None
    return np.array([_rule_weight(rules, r.name) or 1.0 for r in store.routes], np.float64)


def routes_named(store, spec: str) -> "np.ndarray | None":
    """(n_routes,) bool: the store's routes that a pattern of ``spec`` names, whatever its
    weight (a weight of 1 names routes without reweighting them); None for ""."""
    import numpy as np
    rules = parse_sample_weights(spec)
    if not rules:
        return None
    return np.array([_rule_weight(rules, r.name) is not None for r in store.routes])


def _rule_weight(rules, route: str) -> float | None:
    """The weight of the first rule whose pattern matches ``route``; None if none does."""
    return next((weight for rx, weight in rules if _route_matches(rx, route)), None)


def _route_matches(rx: "re.Pattern", route: str) -> bool:
    """A route's directory as dataset_index.txt names it (a trailing "/" dropped) matches
    ``rx`` in full: the one rule of --routes and --sample-weights."""
    return rx.fullmatch(route.rstrip("/")) is not None


def _mix_share(route_of, p_base, p_mix, named) -> dict:
    """The share of the draws that fall on the routes the patterns name (``routes_named``;
    at weight 1 too, so that a DAgger round drawn as often as the rest still says how much of
    the mix it is), without and with the weights; printed so that a run says what mix it
    trained on."""
    import numpy as np
    on = np.array([bool(named[r]) for r in route_of])
    out = {"unweighted": round(float(np.sum(np.asarray(p_base)[on])), 4),
           "weighted": round(float(np.sum(np.asarray(p_mix)[on])), 4)}
    print(f"[train] sample_weights: the routes they name take {out['weighted']:.1%} of the "
          f"draws ({out['unweighted']:.1%} unweighted)", file=sys.stderr, flush=True)
    return out


def _chosen_routes(store, pattern: str) -> list[int]:
    """The store's route numbers whose directory (trailing "/" dropped) matches ``pattern`` in
    full; every route for ""."""
    if not pattern:
        return list(range(len(store.routes)))
    rx = re.compile(pattern)
    chosen = [i for i, r in enumerate(store.routes) if _route_matches(rx, r.name)]
    if not chosen:
        raise ValueError(f"routes: {pattern!r} matches none of the dataset's "
                         f"{len(store.routes)} routes (e.g. {store.routes[0].name!r})")
    return chosen


def _lr_at(step: int, c: TrainConfig) -> float:
    if step < c.warmup:
        return c.lr * (step + 1) / c.warmup
    t = (step - c.warmup) / max(1, c.steps - c.warmup)
    return c.lr * (c.min_lr_ratio + (1 - c.min_lr_ratio) * 0.5 * (1 + math.cos(math.pi * t)))


# --- optimizer / RNG state without pickle ----------------------------------------------------

def _save_trainer(path: str, model, head, opt, step: int, rng, history: dict, c: TrainConfig,
                  ema=None):
    import torch
    from safetensors.torch import save_file
    names = {id(p): n for n, p in _named_params(model, head)}
    tensors = {}
    for group in opt.param_groups:
        for p in group["params"]:
            st = opt.state.get(p)
            if not st:
                continue
            n = names[id(p)]
            tensors[f"exp_avg/{n}"] = st["exp_avg"].contiguous()
            tensors[f"exp_avg_sq/{n}"] = st["exp_avg_sq"].contiguous()
            tensors[f"step/{n}"] = torch.as_tensor(st["step"], dtype=torch.float32).reshape(1)
    if head is not None:
        for k, v in head.state_dict().items():
            tensors[f"head/{k}"] = v.contiguous()
    if ema is not None:
        tensors.update(ema.state_tensors())
    tensors["torch_rng"] = torch.get_rng_state()
    save_file(tensors, os.path.join(path, "trainer.safetensors"))
    with open(os.path.join(path, "trainer.json"), "w") as f:
        json.dump({"step": step, "config": dataclasses.asdict(c),
                   "numpy_rng": rng.bit_generator.state, "history": history,
                   "ema": ema.state_meta() if ema is not None else None}, f)


def _load_trainer(path: str, model, head, opt, rng) -> tuple[int, dict]:
    """Optimizer state, training-only head, step and history from ``path``; the sampler's and
    torch's RNG states too unless ``rng`` is None (a fork keeps its own)."""
    import torch
    from safetensors.torch import load_file
    t = load_file(os.path.join(path, "trainer.safetensors"))
    with open(os.path.join(path, "trainer.json")) as f:
        meta = json.load(f)
    params = dict(_named_params(model, head))
    for group in opt.param_groups:
        for p in group["params"]:
            n = next(k for k, v in params.items() if v is p)
            if f"exp_avg/{n}" in t:
                opt.state[p] = {"step": t[f"step/{n}"].reshape(()).clone(),
                                "exp_avg": t[f"exp_avg/{n}"].clone(),
                                "exp_avg_sq": t[f"exp_avg_sq/{n}"].clone()}
    head_state = {k[5:]: v for k, v in t.items() if k.startswith("head/")}
    if head is not None and head_state:
        head.load_state_dict(head_state)
    elif head is not None:           # a fork whose parent trained without the head
        print(f"[train] {path} holds no training-only head: it starts fresh", file=sys.stderr)
    if rng is not None:
        torch.set_rng_state(t["torch_rng"])
        rng.bit_generator.state = meta["numpy_rng"]
    return int(meta["step"]), meta["history"]


def _load_ema(path: str | None, model, decay: float):
    """The weight average a trainer checkpoint holds, or a fresh one from the weights now."""
    from .ema import WeightAverage
    named = [(n, p) for n, p in model.named_parameters()]
    if not path:
        return WeightAverage(named, decay)
    from safetensors.torch import load_file
    with open(os.path.join(path, "trainer.json")) as f:
        meta = json.load(f).get("ema")
    t = load_file(os.path.join(path, "trainer.safetensors"))
    return WeightAverage.from_state(named, decay, t, meta)


def _named_params(model, head):
    out = [(f"model.{n}", p) for n, p in model.named_parameters()]
    if head is not None:
        out += [(f"head.{n}", p) for n, p in head.named_parameters()]
    return out


# --- batches ---------------------------------------------------------------------------------

def parked_frames(speed, frames, waypoints):
    """(T,) bool for a clip's frames: standing still (speed < 0.3 m/s, every target within
    1 m) with the car never moving again (> 1 m/s) later on its route — parked at the route's
    end, not waiting for traffic. ``speed`` is the route's (n,), ``waypoints`` the clip's
    (T, K, 2)."""
    import numpy as np
    speed = np.asarray(speed, np.float64)
    # moves_after[f]: some frame after f is faster than 1 m/s (a reverse running max)
    fast = speed > 1.0
    moves_after = np.zeros(len(speed), bool)
    moves_after[:-1] = np.logical_or.accumulate(fast[::-1])[::-1][1:]
    return still_frames(speed, frames, waypoints) & ~moves_after[frames]


def still_frames(speed, frames, waypoints):
    """(T,) bool: standing still (speed < 0.3 m/s) with every target within 1 m."""
    import numpy as np
    return (np.asarray(speed)[frames] < 0.3) & (np.abs(waypoints).max(axis=(1, 2)) < 1.0)


def dropped_still_frames(speed, frames, waypoints, still_drop: float, keep_waiting: bool,
                         wait_keep: float, rng):
    """(T,) bool: the clip's frames left out of the waypoint loss. Standing-still frames
    (still_frames) go with probability still_drop — with keep_waiting only the parked ones,
    the waiting ones (still, moving on later) then go with probability 1 − wait_keep."""
    import numpy as np
    still = still_frames(speed, frames, waypoints)
    u = rng.uniform(size=len(still))
    if not keep_waiting:
        return still & (u < still_drop)
    parked = parked_frames(speed, frames, waypoints)
    waiting = still & ~parked
    return (parked & (u < still_drop)) | (waiting & (rng.uniform(size=len(still)) >= wait_keep))


def _clip_batch(specs, store, feats_of, tok, K: int, still_drop: float = 0.0, rng=None,
                prepend_bos: bool = False, keep_waiting: bool = False, wait_keep: float = 1.0,
                divergence: dict | None = None, decision_weight: float = 0.0):
    """ClipSpecs → model inputs, left-padded to the longest clip. ``divergence`` ({route_no:
    (n,)}, apps.data.counterfactual.divergence) with ``decision_weight`` > 0 gives each frame's
    waypoint loss the weight 1 + decision_weight · d ("frame_weight"; None: all alike)."""
    import numpy as np
    import torch
    T = max(len(s.frames) for s in specs)
    B = len(specs)
    feats, wps, wvalid, fvalid, lm, end, texts, iid = [], [], [], [], [], [], [], []
    weigh = bool(divergence) and decision_weight > 0
    fw = []
    for s in specs:
        pad = T - len(s.frames)
        f = feats_of(s)                                                  # (t, N, C)
        feats.append(torch.cat([f.new_zeros((pad,) + f.shape[1:]), f]))
        r = store.routes[s.route_no]
        if s.targets is not None:            # a counterfactual clip: a sibling's labels
            w, v = np.asarray(s.targets), np.ones(s.targets.shape[:2], bool)
        else:
            w, v = np.asarray(r.waypoints[s.frames]), np.asarray(r.waypoint_valid[s.frames])
        wps.append(np.concatenate([np.zeros((pad, K, 2), np.float32), w]))
        ok = v.all(axis=1)
        if still_drop > 0 and rng is not None:
            ok = ok & ~dropped_still_frames(r.speed, s.frames, w, still_drop, keep_waiting,
                                            wait_keep, rng)
        wvalid.append(np.concatenate([np.zeros(pad, bool), ok]))
        fvalid.append(np.arange(T) >= pad)
        ids = np.asarray(r.instruction_id[s.frames], np.int64) if s.instruction_id is None \
            else np.full(len(s.frames), s.instruction_id, np.int64)
        iid.append(np.concatenate([np.full(pad, -1, np.int64), ids]))
        lm.append(np.concatenate([np.zeros(pad, bool), s.lm]))
        if weigh:
            d = divergence.get(s.route_no)
            d = np.zeros(len(s.frames), np.float32) if d is None else d[s.frames]
            fw.append(np.concatenate([np.ones(pad, np.float32), 1.0 + decision_weight * d]))
        e = np.zeros(T, np.int64)
        e[-1] = int(s.end_label)
        end.append(e)
        # arrives after the warm-up; tokenised as the server does (lm.prepend_bos: BOS first)
        segs = [(pad + s.warm, tok.encode(s.instruction, add_bos=prepend_bos))]
        segs += [(pad + i, tok.encode(text)) for i, text in s.notices]
        texts.append(segs)
    return {"feats": torch.stack(feats), "waypoints": torch.from_numpy(np.stack(wps)),
            "target_valid": torch.from_numpy(np.stack(wvalid)),
            "frame_valid": torch.from_numpy(np.stack(fvalid)),
            "lm_frames": torch.from_numpy(np.stack(lm)),
            "end_labels": torch.from_numpy(np.stack(end)), "texts": texts, "B": B,
            "instruction_id": torch.from_numpy(np.stack(iid)),
            "frame_weight": torch.from_numpy(np.stack(fw).astype(np.float32)) if weigh else None}


# --- the loop --------------------------------------------------------------------------------

def train(c: TrainConfig, progress: bool = True, stop_at: int | None = None) -> dict:
    """Run (or resume) training as configured. ``stop_at``: return after that step as if
    interrupted (the checkpoint at ``ckpt`` is written), for resuming later."""
    import numpy as np
    import torch

    from vldrive.checkpoint import load_checkpoint, save_checkpoint
    from vldrive.config import VLDriveConfig, ablate
    from .data import lmdrive
    from .data.clips import ClipSampler, load_entries
    from .data.frames import build_frame_store, to_encoder_inputs
    from vldrive.losses import vldrive_loss
    from vldrive.model import VLDrive
    from .pretrain_head import CommandWaypointHead
    from vldrive.tokenizer import default_tokenizer

    c.validate()
    torch.set_num_threads(c.threads or os.cpu_count() or 1)
    from vldrive.precision import describe
    print(f"[train] compute: {'bf16 autocast' if c.bf16 else 'fp32'} ({describe()})",
          file=sys.stderr, flush=True)
    torch.manual_seed(c.seed)
    rng = np.random.default_rng(c.seed)
    os.makedirs(c.out, exist_ok=True)
    ckpt_dir = os.path.join(c.out, "ckpt")
    resume = os.path.isfile(os.path.join(ckpt_dir, "trainer.json"))
    # a fork that has written its own checkpoint resumes from that, as any run does
    fork = c.fork_from if (c.fork_from and not resume) else None
    stop_at = stop_at or c.stop_at or None

    # model
    start_from = ckpt_dir if resume else (fork or c.init)
    if start_from:
        with open(os.path.join(start_from, "config.json")) as f:
            has_rec = bool(json.load(f).get("has_training_branch"))
        model, tok = load_checkpoint(start_from, with_reconstruction=(c.stage == "lm" and has_rec))
    else:
        model = VLDrive(VLDriveConfig.from_name(c.preset), with_reconstruction=(c.stage == "lm"))
        tok = default_tokenizer()
    if c.ablate:
        ablate(model.cfg, *[n.strip() for n in c.ablate.split(",") if n.strip()])
    if c.stage == "lm" and model.reconstructor is None and model.cfg.pruning.enabled:
        from vldrive.pruning import TokenReconstructor
        e = model.cfg.encoder
        model.reconstructor = TokenReconstructor(e.n_tokens, e.d_model, model.cfg.lm.hidden,
                                                 model.cfg.pruning)
    if c.frame_window:
        model.cfg.frame_window = int(c.frame_window)
    if c.lm_frame_stride:
        model.cfg.lm_frame_stride = int(c.lm_frame_stride)
    if c.end_pos_weight:
        model.cfg.loss.end_pos_weight = float(c.end_pos_weight)
    model.cfg.validate()
    cfg = model.cfg
    model.train()
    head = CommandWaypointHead(cfg) if c.stage == "encoder" else None
    if c.stage == "lm" and c.instruction_weight > 0:
        from .pretrain_head import InstructionHead
        head = InstructionHead(cfg.lm.hidden)

    # data
    from vldrive.sensors import SensorCodec
    lut = SensorCodec(cfg).lut
    store = build_frame_store(c.data, cfg, workers=c.workers, progress=progress)
    chosen = _chosen_routes(store, c.routes)
    train_routes = [i for i in chosen if not _is_val(store.routes[i].name, c.val_fraction)]
    val_routes = [i for i in chosen if _is_val(store.routes[i].name, c.val_fraction)]
    if not train_routes:
        raise ValueError("data: every route fell into the validation split")
    mix = route_weights(store, c.sample_weights)                        # (n_routes,) or None
    named = routes_named(store, c.sample_weights)                       # (n_routes,) or None
    mix_share = None
    amp = dict(device_type="cpu", dtype=torch.bfloat16, enabled=c.bf16)

    if c.stage == "encoder":
        params = list(model.encoder.parameters()) + list(head.parameters())
        for n, p in model.named_parameters():
            p.requires_grad_(n.startswith("encoder."))
        tr = [(i, f) for i in train_routes for f in range(store.routes[i].n)
              if store.routes[i].waypoint_valid[f].all()]
        va = [(i, f) for i in val_routes for f in range(store.routes[i].n)
              if store.routes[i].waypoint_valid[f].all()]
        vrng = np.random.default_rng(12345)
        va = [va[j] for j in vrng.permutation(len(va))[:c.val_items]] if va else []

        def frame_loss(items):
            b = store.batch(items)
            x = to_encoder_inputs(b, lut)
            with torch.autocast(**amp):
                feats = model.encoder(x)                                # (B, N, C)
                pred = head(feats, torch.from_numpy(b["instruction_id"]))
                lane = head.lane_pose(feats).float()                    # (B, 2)
            tgt = torch.from_numpy(b["waypoints"])
            wp_l1 = (pred.float() - tgt).abs().mean()
            lt = torch.from_numpy(b["lane"])                            # (B, 2), NaN: absent
            ok = torch.isfinite(lt).all(-1)                             # (B,)
            if c.lane_weight > 0 and bool(ok.any()):
                err = (lane - torch.nan_to_num(lt)).abs()[ok]            # (B_ok, 2)
                lat_l1, head_l1 = err[:, 0].mean(), err[:, 1].mean()
                lane_l1 = lat_l1 + c.heading_scale * head_l1
            else:
                lane_l1 = lat_l1 = head_l1 = torch.zeros(())
            total = wp_l1 + c.lane_weight * lane_l1
            return total, {"waypoint_l1": float(wp_l1.detach()),
                           "lane_lateral_l1": float(lat_l1.detach()),
                           "lane_heading_l1": float(head_l1.detach())}

        p_tr = None
        if mix is not None:
            p_tr = np.array([mix[i] for i, _ in tr], np.float64)
            p_tr /= p_tr.sum()
            mix_share = _mix_share([i for i, _ in tr], np.full(len(tr), 1.0 / len(tr)), p_tr,
                                   named)

        def train_loss():
            if p_tr is None:              # the draws of every run before sample_weights
                items = [tr[j] for j in rng.integers(0, len(tr), c.batch)]
            else:
                items = [tr[j] for j in rng.choice(len(tr), c.batch, p=p_tr)]
            return frame_loss(items)

        @torch.no_grad()
        def validate():
            model.eval(), head.eval()
            tot: dict[str, float] = {}
            n = 0
            for s in range(0, len(va), 64):
                _, parts = frame_loss(va[s:s + 64])
                for k, v in parts.items():
                    tot[k] = tot.get(k, 0.0) + v * len(va[s:s + 64])
                n += len(va[s:s + 64])
            model.train(), head.train()
            return {k: v / max(n, 1) for k, v in tot.items()} or {"waypoint_l1": float("nan")}
    else:
        entries = load_entries(c.data, store)
        notices = lmdrive.read_notices(os.path.join(c.data, "notice_instruction_list.json"))
        tr_e = [e for e in entries if e["route_no"] in set(train_routes)]
        va_e = [e for e in entries if e["route_no"] in set(val_routes)]
        # w/o DDIA is served its window's sequence run again each step: its clips hold at
        # most the window's LM frames, so no trained frame sees one the server has evicted
        max_lm = cfg.frame_window if cfg.lm.attention == "causal" else 0
        cf, div = None, None
        if c.counterfactual > 0 or c.decision_weight > 0:
            from .data.counterfactual import divergence, read_counterfactual
            cf = read_counterfactual(c.data, store.route_no)
            if not any(e["route_no"] in cf for e in tr_e):
                name = "counterfactual" if c.counterfactual > 0 else "decision_weight"
                raise ValueError(f"{name}: no training route has counterfactual labels "
                                 f"(run `vldrive collect --out {c.data} --relabel`)")
            if c.decision_weight > 0:
                div = divergence(cf, store)
            n_cf = sum(e["route_no"] in cf and int(e["start_frame"]) == 0 for e in tr_e)
            print(f"[train] counterfactual: {n_cf} training routes' first instructions have "
                  f"sibling labels, p={c.counterfactual:g}, decision weight "
                  f"{c.decision_weight:g}", flush=True)
        sampler = ClipSampler(tr_e, notices, c.clip_frames, cfg.lm_frame_stride, c.p_end,
                              cfg.mefa.memory_frames,
                              route_weight=None if mix is None else (lambda i: mix[i]),
                              max_lm_frames=max_lm, counterfactual=cf,
                              p_counterfactual=c.counterfactual,
                              p_decision=c.counterfactual_decisions)
        if mix is not None:
            mix_share = _mix_share([e["route_no"] for e in tr_e], sampler.p_unweighted,
                                   sampler.p, named)
        vsampler = ClipSampler(va_e, notices, c.clip_frames, cfg.lm_frame_stride, c.p_end,
                               cfg.mefa.memory_frames, max_lm_frames=max_lm) \
            if va_e else None
        K = cfg.heads.num_waypoints
        if c.train_encoder:
            for p in model.encoder.parameters():
                p.requires_grad_(True)

            def feats_of(s):
                x = to_encoder_inputs(store.batch([(s.route_no, int(f)) for f in s.frames]),
                                      lut)
                with torch.autocast(**amp):
                    return model.encoder(x)
        else:
            from .data.features import build_feature_cache
            for p in model.encoder.parameters():
                p.requires_grad_(False)
            cache = build_feature_cache(store, model.encoder, lut,
                                        dtype=torch.bfloat16 if c.bf16 else torch.float32,
                                        progress=progress, fast=c.fast_features)

            def feats_of(s):
                return cache.clip(s.route_no, s.frames)
        params = [p for p in model.parameters() if p.requires_grad]
        if head is not None:
            params += list(head.parameters())

        def clip_loss(specs, sample=None, drop_rng=None):
            b = _clip_batch(specs, store, feats_of, tok, K, c.still_drop, drop_rng,
                            cfg.lm.prepend_bos, c.keep_waiting, c.wait_keep,
                            divergence=div, decision_weight=c.decision_weight)
            with torch.autocast(**amp):
                out = model.forward_clip(b["feats"], b["texts"], lm_frames=b["lm_frames"],
                                         frame_valid=b["frame_valid"], sample=sample,
                                         lm_only=True, fused=True)
            terms = vldrive_loss(out, b["waypoints"], b["end_labels"], cfg,
                                 frame_valid=b["frame_valid"] & b["target_valid"],
                                 frame_weight=b["frame_weight"])
            b["instr_correct"] = None
            if head is not None:
                # the instruction in force, at every LM frame that has one
                ids = b["instruction_id"]                                   # (B, T)
                sup = out.lm_frames & b["frame_valid"] & (ids >= 0)
                logits = head(out.hidden.float())                           # (B, T, n_ids)
                ce = torch.nn.functional.cross_entropy(
                    logits.reshape(-1, logits.shape[-1]), ids.clamp(min=0).reshape(-1),
                    reduction="none").reshape(ids.shape)
                instr = (ce * sup).sum() / sup.sum().clamp(min=1)
                terms.total = terms.total + c.instruction_weight * instr
                b["instr_loss"] = instr
                b["instr_correct"] = ((logits.argmax(-1) == ids) & sup).sum(), sup.sum()
            return terms, out, b

        def train_loss():
            terms, _, b = clip_loss([sampler.sample(rng) for _ in range(c.batch)],
                                    drop_rng=rng)
            parts = terms.as_floats()
            if head is not None:
                parts["instruction"] = float(b["instr_loss"].detach())
            return terms.total, parts

        val_clips = vsampler.fixed(c.val_items, seed=12345) if vsampler else []

        @torch.no_grad()
        def validate():
            model.eval()
            l1s, acc, keep, n_end = [], [], [], 0
            tp = fp = fn = 0
            ic = it = 0
            for s in range(0, len(val_clips), 8):
                terms, out, b = clip_loss(val_clips[s:s + 8], sample=False)
                sup = (out.lm_frames & b["frame_valid"] & b["target_valid"])
                err = (out.waypoints.float() - b["waypoints"]).abs().mean((-1, -2))
                l1s.append(float((err * sup).sum() / sup.sum().clamp(min=1)))
                last = out.end_logits[:, -1].float().argmax(-1)
                acc += (last == b["end_labels"][:, -1]).tolist()
                n_end += int(b["end_labels"][:, -1].sum())
                # the flag as serving fires it (P(end) > end_threshold), over every
                # supervised LM frame: precision / recall of "the instruction is done"
                fired = out.end_logits.float().softmax(-1)[..., 1] > cfg.end_threshold
                truth = b["end_labels"] > 0
                tp += int((fired & truth & sup).sum())
                fp += int((fired & ~truth & sup).sum())
                fn += int((~fired & truth & sup).sum())
                fv = b["frame_valid"] & out.connected
                keep.append(float((out.keep.float().mean(-1) * fv).sum() / fv.sum()))
                if b["instr_correct"] is not None:
                    ic, it = ic + int(b["instr_correct"][0]), it + int(b["instr_correct"][1])
            model.train()
            return {"waypoint_l1": float(np.mean(l1s)) if l1s else float("nan"),
                    "end_acc": float(np.mean(acc)) if acc else float("nan"),
                    "end_positives": n_end,
                    "end_precision": tp / (tp + fp) if tp + fp else float("nan"),
                    "end_recall": tp / (tp + fn) if tp + fn else float("nan"),
                    "end_fired": tp + fp,
                    "kept_ratio": float(np.mean(keep)) if keep else float("nan"),
                    "keep_target": cfg.pruning.keep_ratio,
                    **({"instruction_acc": ic / it if it else float("nan")}
                       if head is not None else {})}

    opt = torch.optim.AdamW(params, lr=c.lr, weight_decay=c.weight_decay, betas=(0.9, 0.95))
    step, history = 0, {"train": [], "val": []}
    if resume:
        step, history = _load_trainer(ckpt_dir, model, head, opt, rng)
        print(f"[train] resumed from {ckpt_dir} at step {step}", file=sys.stderr)
    elif fork:
        # the RNGs stay as this run's seed left them: the draws from here on are the fork's own
        step, history = _load_trainer(fork, model, head, opt, rng=None)
        print(f"[train] forked from {fork} at step {step}, seed {c.seed}", file=sys.stderr)
    ema = None
    if c.ema:
        ema = _load_ema(ckpt_dir if resume else fork, model, c.ema)
        print(f"[train] weight average: decay {c.ema}, {ema.updates} updates so far",
              file=sys.stderr)

    def checkpoint(path, final=False):
        tmp = path + ".tmp"
        if os.path.isdir(tmp):
            shutil.rmtree(tmp)
        meta = {"train": dataclasses.asdict(c), "step": step,
                "val": history["val"][-1] if history["val"] else None}
        if final and ema is not None:
            meta["weights"] = {"ema_decay": ema.decay, "ema_updates": ema.updates}
            with ema.swapped_in():
                save_checkpoint(model, tmp, tok, include_training=False, metadata=meta)
        else:
            save_checkpoint(model, tmp, tok, include_training=not final, metadata=meta)
        if not final:
            _save_trainer(tmp, model, head, opt, step, rng, history, c, ema)
        if os.path.isdir(path):
            shutil.rmtree(path)
        os.replace(tmp, path)

    bar = None
    if progress:
        try:
            from tqdm import tqdm
            bar = tqdm(total=c.steps, initial=step, desc=f"train {c.stage}", unit="step")
        except ImportError:
            pass
    t0 = time.perf_counter()
    while step < c.steps:
        lr = _lr_at(step, c)
        for g in opt.param_groups:
            g["lr"] = lr
        loss, parts = train_loss()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        gnorm = float(torch.nn.utils.clip_grad_norm_(params, c.grad_clip))
        opt.step()
        if ema is not None:
            ema.update()
        step += 1
        rec = {"step": step, "loss": float(loss.detach()), "lr": lr, "grad_norm": gnorm, **parts}
        history["train"].append(rec)
        if bar is not None:
            bar.update(1)
            bar.set_postfix(loss=f"{rec['loss']:.3f}")
        if step % c.val_every == 0 or step == c.steps:
            v = {"step": step, **validate()}
            if ema is not None:
                with ema.swapped_in():
                    v["ema"] = validate()
            history["val"].append(v)
            print(f"[train] step {step} val " + " ".join(
                f"{k}={x:.4f}" if isinstance(x, float) else f"{k}={x}" for k, x in v.items()
                if k not in ("step", "ema")), file=sys.stderr, flush=True)
            if ema is not None:
                print(f"[train] step {step} val (average) waypoint_l1="
                      f"{v['ema']['waypoint_l1']:.4f}", file=sys.stderr, flush=True)
        if step % c.ckpt_every == 0 or step == c.steps or step == stop_at:
            checkpoint(ckpt_dir)
        if step == stop_at:
            return {"out": ckpt_dir, "step": step, "interrupted": True}
    if bar is not None:
        bar.close()
    final = os.path.join(c.out, "model")
    if ema is not None:
        raw = os.path.join(c.out, "model-raw")
        ema_now, ema = ema, None          # the weights as trained, then the average
        checkpoint(raw, final=True)
        ema = ema_now
    checkpoint(final, final=True)
    with open(os.path.join(c.out, "history.json"), "w") as f:
        json.dump(history, f)
    _plot(history, os.path.join(c.out, "loss.png"), c.stage)
    return {"out": final, "step": step, "wall_s": round(time.perf_counter() - t0, 1),
            "val": history["val"][-1] if history["val"] else None,
            "routes": {"train": len(train_routes), "val": len(val_routes)},
            "mix_share": mix_share,
            **({"raw": os.path.join(c.out, "model-raw")} if ema is not None else {}),
            "train_loss_first": history["train"][0]["loss"] if history["train"] else None,
            "train_loss_last": history["train"][-1]["loss"] if history["train"] else None}


def _plot(history: dict, path: str, stage: str) -> None:
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
        import numpy as np
    except ImportError:          # the [sim] extra brings matplotlib; training works without
        return
    tr = history["train"]
    if not tr:
        return
    s = np.array([r["step"] for r in tr])
    y = np.array([r["loss"] for r in tr])
    k = max(1, len(y) // 50)
    smooth = np.convolve(y, np.ones(k) / k, mode="valid")
    fig, ax = plt.subplots(figsize=(7, 4))
    ax.plot(s, y, alpha=0.25, label="train loss")
    ax.plot(s[k - 1:], smooth, label=f"train loss ({k}-step mean)")
    if history["val"]:
        ax.plot([v["step"] for v in history["val"]], [v["waypoint_l1"] for v in history["val"]],
                "o-", label="val waypoint L1 (m)")
        avg = [v for v in history["val"] if "ema" in v]
        if avg:
            ax.plot([v["step"] for v in avg], [v["ema"]["waypoint_l1"] for v in avg],
                    "s--", label="val waypoint L1, weight average (m)")
    ax.set_xlabel("step")
    ax.set_yscale("log")
    ax.set_title(f"vldrive train --stage {stage}")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


# --- CLI -------------------------------------------------------------------------------------

def add_arguments(p) -> None:
    p.add_argument("--data", required=True, help="dataset root (LMDrive layout)")
    p.add_argument("--out", default=None, help="run directory (default runs/train-<stage>)")
    p.add_argument("--recipe", choices=sorted(TRAIN_PRESETS),
                   help="a named set of the options below (flags given explicitly win)")
    for f in dataclasses.fields(TrainConfig):
        if f.name in ("data", "out"):
            continue
        flag = "--" + f.name.replace("_", "-")
        if f.type in ("bool", bool, "bool | None"):
            p.add_argument(flag, action=__import__("argparse").BooleanOptionalAction,
                           default=None)
        else:
            typ = {"int": int, "float": float}.get(str(f.type), str)
            p.add_argument(flag, type=typ, default=None)
    p.add_argument("--export", help="also copy the final serving checkpoint here")
    p.add_argument("--no-progress", action="store_true")


def config_from_args(args) -> TrainConfig:
    kw = dict(TRAIN_PRESETS[args.recipe]) if args.recipe else {}
    for f in dataclasses.fields(TrainConfig):
        v = getattr(args, f.name, None)
        if v is not None:
            kw[f.name] = v
    kw["data"] = args.data
    kw.setdefault("out", args.out or f"runs/train-{kw.get('stage', 'lm')}")
    if args.out:
        kw["out"] = args.out
    return TrainConfig(**kw).validate()


def run(args) -> int:
    c = config_from_args(args)
    # this process trains and ends: keep freed tensors' memory in the heap (no mmap / page
    # faults per big tensor; bench/results/malloc.md: ×1.04–1.05 a step). Here, not in train():
    # a library caller (the tests) keeps its allocator as it is
    from vldrive.malloc import keep_freed_memory, state
    keep_freed_memory()
    print(f"[train] malloc: {state()}", file=sys.stderr, flush=True)
    res = train(c, progress=not args.no_progress)
    if args.export:
        if os.path.isdir(args.export):
            shutil.rmtree(args.export)
        shutil.copytree(res["out"], args.export)
        res["exported"] = args.export
    print(json.dumps(res, indent=1))
    return 0
