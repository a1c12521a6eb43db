"""Training clips over a frame store: the LMDrive sampling, with random end frames.

An LMDrive navigation entry is one instruction from ``start_frame`` to ``end_frame`` (the frame
at which it is complete). LMDrive trains on the clip ending at ``end_frame``; a model that
drives must also predict *during* the instruction, so a clip here ends at a random frame ``l``
of the entry (at ``end_frame`` with probability ``p_end``, where the end label is 1), and
covers the sensor frames ``max(start, l − max_frames + 1) … l`` (the memory-bank rate).

Which of them enter the LM is what the server does (vldrive/session.py ``commits_next``): the
LM cache takes every ``stride``-th frame counted FORWARD from the instruction's start (the
server's reset: a new instruction clears the LM's frames), and the newest frame is always
predicted against that cache — so when ``l − start`` is odd at stride 2, the newest visual block
sits 0.1 s after the last cached one. Counting back from ``l`` instead (always 0.2 s apart)
trained a layout half of all served predictions never have. A clip never crosses the start of
its instruction's LM sequence; the memory bank and the notices are carried in as the server keeps
them (see ``clip``).
Clips of one batch are left-padded to a common length (``frame_valid`` False).
"""
from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass

import numpy as np

from . import lmdrive
from .frames import FrameStore

__all__ = ["ClipSpec", "ClipSampler", "load_entries"]


@dataclass
class ClipSpec:
    route_no: int
    frames: np.ndarray          # (T,) sensor frames, consecutive
    instruction: str
    notices: list[tuple[int, str]]     # (clip frame index, text)
    end_label: bool             # the clip ends where the instruction is complete
    lm: np.ndarray | None = None       # (T,) bool: the frames in the LM sequence (as served)
    warm: int = 0               # leading memory-only frames (before the clip's instruction)
    # a counterfactual clip (apps.data.counterfactual): a sibling route's waypoint targets
    # (T, K, 2) and instruction id replace the route's own; None: the frame store's
    targets: np.ndarray | None = None
    instruction_id: int | None = None


def load_entries(root: str, store: FrameStore, skip_bad_cases: bool = True) -> list[dict]:
    out = []
    for e in lmdrive.read_navigation(os.path.join(root, "navigation_instruction_list.txt")):
        if skip_bad_cases and bool(e.get("bad_case", False)):
            continue
        route = lmdrive._norm(e["route_path"])
        if route not in store.route_no:
            raise ValueError(f"navigation entry {e['_line']}: route {route!r} is not in the store")
        e = dict(e, route_no=store.route_no[route])
        out.append(e)
    return out


class ClipSampler:
    def __init__(self, entries: list[dict], notices: dict[str, list[tuple[int, str]]],
                 max_frames: int = 80, stride: int = 2, p_end: float = 0.25,
                 memory_frames: int = 0, route_weight=None, max_lm_frames: int = 0,
                 counterfactual: dict[int, list[dict]] | None = None,
                 p_counterfactual: float = 0.0, p_decision: float = 0.0,
                 decision_frames: int = 20):
        """``route_weight(route_no) -> float`` multiplies each entry's sampling weight (a
        training mix: e.g. intersections ×2); None: every route alike. ``max_lm_frames`` > 0
        cuts a clip from the front to its last that many LM frames (the frames before become
        memory-only warm-up, as the server's memory bank still holds them): a model with plain
        causal attention (w/o DDIA) is served its window's sequence run again each step, so a
        clip longer than the window would train contexts it is never served.
        ``counterfactual`` ({route_no: [alternative]}, ``read_counterfactual``): a clip of a
        route's first instruction that ends on a frame an alternative labels is, with
        probability ``p_counterfactual``, given one such alternative's (at random) text,
        instruction id and targets. ``p_decision``: that share of the clips is instead drawn
        to end in a decision window — the last ``decision_frames`` labelled frames of a
        (route, alternative) pair at random, just before the routes part, where the plans for
        the instructions differ — and is then swapped as any other clip (so about
        ``p_counterfactual`` of them carry a sibling's labels, the rest the route's own)."""
        if not entries:
            raise ValueError("no navigation entries to sample clips from")
        self.entries = entries
        self.notices = notices
        self.max_frames, self.stride, self.p_end = int(max_frames), int(stride), float(p_end)
        self.memory_frames = int(memory_frames)
        self.max_lm_frames = int(max_lm_frames)
        self.counterfactual = counterfactual or {}
        self.p_counterfactual = float(p_counterfactual)
        self.p_decision = float(p_decision)
        self.decision_frames = int(decision_frames)
        # (entry, number of labelled frames) per (route, alternative): the decision windows
        self._decisions = [(e, len(a["waypoints"])) for e in entries
                           if int(e["start_frame"]) == 0
                           for a in self.counterfactual.get(e["route_no"], [])
                           if 0 < len(a["waypoints"]) <= int(e["end_frame"]) + 1]
        if self.p_decision > 0 and not self._decisions:
            raise ValueError("p_decision: no entry has counterfactual labels to draw a "
                             "decision window from")
        n = np.array([e["end_frame"] - e["start_frame"] + 1 for e in entries], np.float64)
        # longer instructions give more distinct clips, but a short turn instruction matters as
        # much as a long "follow the road": weight by length, capped at one full clip
        w = np.minimum(n, self.max_frames)
        self.p_unweighted = w / w.sum()
        if route_weight is not None:
            w = w * np.array([float(route_weight(e["route_no"])) for e in entries], np.float64)
            if not w.sum() > 0:
                raise ValueError("route_weight: every entry has weight 0")
        self.p = w / w.sum()

    def clip(self, entry: dict, last: int, end_label: bool) -> ClipSpec:
        start = int(entry["start_frame"])
        first = max(start, last - self.max_frames + 1)
        if self.max_lm_frames:
            cand = np.arange(first, last + 1)
            lm_at = cand[self.lm_mask(cand, start)]
            first = int(lm_at[max(0, len(lm_at) - self.max_lm_frames)])
        # the memory bank as the server holds it: it keeps the last Z sensor frames across
        # instructions, so up to Z frames before the clip (of this route, the previous
        # instruction's too) lead it as memory-only frames (never in the LM, no targets)
        warm = min(self.memory_frames, first)
        frames = np.arange(first - warm, last + 1)
        route = lmdrive._norm(entry["route_path"])
        # notices as the server holds them: one that arrived since the instruction's start but
        # before the clip's first frame is still in force (a new instruction drops them)
        notices = [(warm + max(0, int(fid) - first), text)
                   for fid, text in self.notices.get(route, []) if start <= fid <= last]
        lm = self.lm_mask(frames, start)
        lm[:warm] = False
        return ClipSpec(entry["route_no"], frames, str(entry["instruction"]), notices, end_label,
                        lm, warm)

    def sample(self, rng: np.random.Generator) -> ClipSpec:
        if self.p_decision > 0 and rng.uniform() < self.p_decision:
            e, n = self._decisions[int(rng.integers(len(self._decisions)))]
            last = int(rng.integers(max(0, n - self.decision_frames), n))
            return self.swap(e, self.clip(e, last, last == int(e["end_frame"])), rng)
        e = self.entries[int(rng.choice(len(self.entries), p=self.p))]
        s, t = int(e["start_frame"]), int(e["end_frame"])
        if rng.uniform() < self.p_end:
            spec = self.clip(e, t, True)
        else:
            last = int(rng.integers(s, t + 1))
            spec = self.clip(e, last, last == t)
        if self.p_counterfactual > 0:
            spec = self.swap(e, spec, rng)
        return spec

    def swap(self, entry: dict, spec: ClipSpec, rng: np.random.Generator) -> ClipSpec:
        """``spec``, or with probability p_counterfactual its counterfactual twin (a draw only
        where some alternative labels every frame of it)."""
        alts = self.counterfactual.get(entry["route_no"], [])
        if int(entry["start_frame"]) != 0 or not alts:
            return spec                 # the alternatives replace the route's first instruction
        last = int(spec.frames[-1])
        cands = [a for a in alts if last < len(a["waypoints"])]
        if not cands or rng.uniform() >= self.p_counterfactual:
            return spec
        a = cands[int(rng.integers(len(cands)))]
        return dataclasses.replace(spec, instruction=str(a["instruction"]),
                                   targets=a["waypoints"][spec.frames],
                                   instruction_id=int(a["instruction_id"]), end_label=False)

    def fixed(self, n: int, seed: int = 0) -> list[ClipSpec]:
        """A deterministic set of clips (validation)."""
        rng = np.random.default_rng(seed)
        return [self.sample(rng) for _ in range(n)]

    def lm_mask(self, frames: np.ndarray, start: int) -> np.ndarray:
        """(T,) bool for the clip's sensor frames: the frames the server committed to the LM
        cache (every stride-th from the instruction's start ``start``) and the newest one
        (always predicted, committed or not)."""
        lm = ((np.asarray(frames) - int(start)) % self.stride) == 0
        lm[-1] = True
        return lm
