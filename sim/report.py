"""Load-test report: per load step offered vs achieved frames/s, latency percentiles, goodput,
errors by code, frames never sent, server-side timings, generator lateness; the knee marked.

Outputs: a terminal table (`LoadReport.table()`), JSON (`to_json()`), Markdown
(`to_markdown()`) and a PNG (`write_png()`: latency percentiles and throughput vs offered load,
plus a time series); `LoadReport.write(dir)` writes `load.json`, `load.md` and `load.png`.

Definitions (all per load step; a step is N vehicles x R Hz for D seconds):

- offered frames: frames *due* within the step window, every vehicle on its own fixed schedule
  (nominal offered frames/s = vehicles x rate).
- sent = ok + sum(errors by code); offered = sent + sum(not sent by reason).
- latency: from a frame's *scheduled* (due) time to its answer, never from the moment it was
  sent (no coordinated omission). Percentiles are nearest-rank over answered frames (in skip
  mode also over skipped frames, measured to the answer that superseded them).
- rtt: from the moment a request left to its answer; what a closed-loop tool would report.
  Shown only to expose the difference.
- achieved frames/s: ok answers received inside the step window / step duration.
- goodput: answers within the deadline (default 100 ms, one 10 Hz frame) of their due time;
  goodput frames/s = those / duration, goodput % = those / offered frames.
- knee: the first step whose p99 exceeds the deadline or whose achieved frames/s fall below
  95% of offered (`find_knee`).
- generator lag: how long a frame waited on the load generator itself after it was both due
  and sendable (its session free); the report warns when its p99 exceeds 10% of the deadline,
  because then the generator, not the server, shaped the numbers.
"""
from __future__ import annotations

import json
import math
import time
from array import array
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

DEADLINE_MS = 100.0
PERCENTILES = (50.0, 90.0, 95.0, 99.0, 99.9)
KNEE_ACHIEVED_RATIO = 0.95
LAG_WARN_FRACTION = 0.1          # of the deadline


def _pkey(p: float) -> str:
    return "p" + (f"{p:g}")


def percentiles(values, ps=PERCENTILES) -> dict:
    """Nearest-rank percentiles (the smallest sample with at least p% of samples <= it)."""
    out = {"n": len(values)}
    if not len(values):
        out.update({_pkey(p): None for p in ps})
        out.update({"mean": None, "max": None})
        return out
    s = sorted(values)
    n = len(s)
    for p in ps:
        rank = max(1, math.ceil(p / 100.0 * n))
        out[_pkey(p)] = round(s[rank - 1], 3)
    out["mean"] = round(sum(s) / n, 3)
    out["max"] = round(s[-1], 3)
    return out


@dataclass
class StepSamples:
    """Raw samples of one load step, filled by the generator (sim.load)."""
    index: int
    vehicles: int
    rate_hz: float
    duration_s: float
    t_start: float = 0.0                  # seconds since the run started
    offered: int = 0
    sent: int = 0
    ok: int = 0
    ok_in_window: int = 0
    good: int = 0                         # ok with latency <= deadline
    errors: Counter = field(default_factory=Counter)
    not_sent: Counter = field(default_factory=Counter)
    latency_ms: array = field(default_factory=lambda: array("d"))     # own answers
    answer_t: array = field(default_factory=lambda: array("d"))       # s since step start
    stale_ms: array = field(default_factory=lambda: array("d"))       # skipped frames
    rtt_ms: array = field(default_factory=lambda: array("d"))
    lag_ms: array = field(default_factory=lambda: array("d"))
    loop_lag_ms: array = field(default_factory=lambda: array("d"))
    queue_ms: array = field(default_factory=lambda: array("d"))
    model_ms: array = field(default_factory=lambda: array("d"))
    total_ms: array = field(default_factory=lambda: array("d"))
    batch: array = field(default_factory=lambda: array("d"))
    error_t: array = field(default_factory=lambda: array("d"))        # s since step start
    create_ms: array = field(default_factory=lambda: array("d"))
    sessions_opened: int = 0
    sessions_failed: int = 0
    sessions_closed: int = 0
    churned: int = 0
    routes_done: int = 0
    create_errors: Counter = field(default_factory=Counter)
    notes: list = field(default_factory=list)


def _median(a) -> float | None:
    if not len(a):
        return None
    return percentiles(a, (50.0,))["p50"]


def _series(s: StepSamples, bucket_s: float = 1.0) -> list[dict]:
    n = max(1, math.ceil(s.duration_s / bucket_s))
    lat: list[list[float]] = [[] for _ in range(n + 64)]
    for t, v in zip(s.answer_t, s.latency_ms):
        i = int(t // bucket_s)
        if 0 <= i < len(lat):
            lat[i].append(v)
    errs = Counter(int(t // bucket_s) for t in s.error_t)
    last = max([i for i, b in enumerate(lat) if b] + [k for k in errs] + [n - 1])
    out = []
    for i in range(last + 1):
        p = percentiles(lat[i], (50.0, 99.0)) if i < len(lat) else percentiles([], (50.0, 99.0))
        out.append({"t": round(s.t_start + i * bucket_s, 3), "answers_per_s":
                    round(len(lat[i]) / bucket_s, 2) if i < len(lat) else 0.0,
                    "errors_per_s": round(errs.get(i, 0) / bucket_s, 2),
                    "p50_ms": p["p50"], "p99_ms": p["p99"], "in_window": i < n})
    return out


def summarise(s: StepSamples, deadline_ms: float = DEADLINE_MS) -> dict:
    """One load step's numbers (what the JSON report holds per step)."""
    d = s.duration_s
    lat = percentiles(list(s.latency_ms) + list(s.stale_ms))
    lag = percentiles(s.lag_ms, (50.0, 99.0))
    loop_lag = percentiles(s.loop_lag_ms, (50.0, 99.0))
    lag_limit = LAG_WARN_FRACTION * deadline_ms
    behind = bool(lag["p99"] is not None and lag["p99"] > lag_limit) or bool(
        loop_lag["p99"] is not None and loop_lag["p99"] > lag_limit)
    server = {}
    for name, arr in (("queue", s.queue_ms), ("model", s.model_ms), ("total", s.total_ms)):
        if len(arr):
            p = percentiles(arr, (50.0, 99.0))
            server[f"{name}_p50_ms"] = p["p50"]
            server[f"{name}_p99_ms"] = p["p99"]
    out = {
        "index": s.index, "vehicles": s.vehicles, "rate_hz": s.rate_hz, "duration_s": round(d, 3),
        "t_start_s": round(s.t_start, 3),
        "nominal_fps": round(s.vehicles * s.rate_hz, 3),
        "offered_frames": s.offered,
        "offered_fps": round(s.offered / d, 3) if d else 0.0,
        "sent": s.sent, "ok": s.ok, "ok_in_window": s.ok_in_window,
        "errors": dict(sorted(s.errors.items())),
        "error_count": sum(s.errors.values()),
        "not_sent": dict(sorted(s.not_sent.items())),
        "not_sent_count": sum(s.not_sent.values()),
        "achieved_fps": round(s.ok_in_window / d, 3) if d else 0.0,
        "goodput_frames": s.good,
        "goodput_fps": round(s.good / d, 3) if d else 0.0,
        "goodput_ratio": round(s.good / s.offered, 4) if s.offered else None,
        "latency_ms": lat,
        "rtt_ms": percentiles(s.rtt_ms, (50.0, 99.0)),
        "server_ms": server,
        "batch_size_mean": round(sum(s.batch) / len(s.batch), 3) if len(s.batch) else None,
        "generator": {"lag_p50_ms": lag["p50"], "lag_p99_ms": lag["p99"],
                      "lag_max_ms": lag["max"], "loop_lag_p99_ms": loop_lag["p99"],
                      "loop_lag_max_ms": loop_lag["max"], "behind_schedule": behind,
                      "limit_ms": lag_limit},
        "sessions": {"opened": s.sessions_opened, "failed": s.sessions_failed,
                     "closed": s.sessions_closed, "churned": s.churned,
                     "create_errors": dict(s.create_errors),
                     "create_p50_ms": _median(s.create_ms)},
        "routes_done": s.routes_done,
        "notes": list(s.notes),
        "series": _series(s),
    }
    out["saturated"] = is_saturated(out, deadline_ms)
    return out


def _over(step: dict, deadline_ms: float, ratio: float) -> bool:
    p99 = step["latency_ms"].get("p99")
    offered = step.get("offered_fps") or step.get("nominal_fps") or 0.0
    return (p99 is None or p99 > deadline_ms
            or step.get("achieved_fps", 0.0) < ratio * offered)


def is_saturated(step: dict, deadline_ms: float = DEADLINE_MS, ratio: float = 0.9) -> bool:
    """The ramp's stop rule: achieved < 90% of offered, or p99 over the deadline."""
    return _over(step, deadline_ms, ratio)


def find_knee(steps: list[dict], deadline_ms: float = DEADLINE_MS,
              ratio: float = KNEE_ACHIEVED_RATIO) -> int | None:
    """Position (in `steps`) of the first step whose p99 exceeds the deadline or whose
    achieved frames/s fall below `ratio` x offered; None when every step kept up."""
    for i, st in enumerate(steps):
        if _over(st, deadline_ms, ratio):
            return i
    return None


SEMANTICS = (
    "Open-loop arrival: every vehicle has a fixed schedule (frame k due at start + phase + "
    "k/rate, phases spread evenly over one period); a frame is due at its time whether or "
    "not the previous answer has come back. A session allows one step in flight, so a due "
    "frame whose session is busy waits in the vehicle's queue and is sent the moment the "
    "previous answer arrives ({late}); latency is measured from the due time, so time spent "
    "queued behind a slow answer counts (no coordinated omission). Frame indices always "
    "increase (index = schedule slot). After the step window, queued frames keep being sent "
    "for the drain time; what is still queued then counts as not sent (backlog), what is "
    "still in flight as an error (CUTOFF).")
LATE_TEXT = {
    "queue": "late mode `queue`: every due frame is sent, in order, however late",
    "skip": "late mode `skip`: when a newer frame is already due by then, the older ones are "
            "skipped (counted as not sent, `skipped`) and only the newest is sent, as a real "
            "vehicle sends its newest sensors; a skipped frame's latency is measured from its "
            "own due time to the answer of the frame that superseded it",
}


def _fmt(v, nd=1) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:.{nd}f}"
    return str(v)


def _codes(d: dict) -> str:
    return ", ".join(f"{k} {v}" for k, v in d.items()) if d else "0"


@dataclass
class LoadReport:
    config: dict
    steps: list = field(default_factory=list)             # summarise() dicts
    warnings: list = field(default_factory=list)
    stopped: str = ""                                     # why the ramp stopped early
    started_at: float = field(default_factory=time.time)
    wall_s: float = 0.0

    @property
    def deadline_ms(self) -> float:
        return float(self.config.get("deadline_ms", DEADLINE_MS))

    @property
    def knee(self) -> int | None:
        return find_knee(self.steps, self.deadline_ms)

    def semantics(self) -> str:
        return SEMANTICS.format(late=LATE_TEXT.get(self.config.get("late", "queue"), ""))

    # ------------------------------------------------------------------ formats
    def to_json(self) -> dict:
        k = self.knee
        return {
            "format": "vldrive-sim-load", "version": 1,
            "started_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(self.started_at)),
            "wall_s": round(self.wall_s, 3),
            "config": self.config, "semantics": self.semantics(),
            "deadline_ms": self.deadline_ms,
            "knee_step": k, "knee": None if k is None else {
                "vehicles": self.steps[k]["vehicles"], "rate_hz": self.steps[k]["rate_hz"],
                "offered_fps": self.steps[k]["offered_fps"]},
            "max_sustained_fps": self.max_sustained_fps(),
            "stopped": self.stopped, "warnings": list(self.warnings), "steps": self.steps,
        }

    def max_sustained_fps(self) -> float | None:
        k = self.knee
        good = self.steps if k is None else self.steps[:k]
        return max((s["achieved_fps"] for s in good), default=None)

    _COLS = ("step", "load", "offered/s", "achieved/s", "goodput", "p50", "p90", "p95", "p99",
             "p99.9", "errors", "not sent", "queue p50", "model p50", "gen lag p99")

    def rows(self) -> list[list[str]]:
        k = self.knee
        rows = []
        for i, s in enumerate(self.steps):
            lat = s["latency_ms"]
            gr = s["goodput_ratio"]
            rows.append([
                str(s["index"]) + (" <knee" if i == k else ""),
                f"{s['vehicles']}x{s['rate_hz']:g}Hz", _fmt(s["offered_fps"]),
                _fmt(s["achieved_fps"]),
                "-" if gr is None else f"{100 * gr:.1f}%",
                *(_fmt(lat[_pkey(p)]) for p in PERCENTILES),
                _codes(s["errors"]), _codes(s["not_sent"]),
                _fmt(s["server_ms"].get("queue_p50_ms")), _fmt(s["server_ms"].get("model_p50_ms")),
                _fmt(s["generator"]["lag_p99_ms"]) + (" !" if s["generator"]["behind_schedule"]
                                                      else ""),
            ])
        return rows

    def table(self) -> str:
        rows = [list(self._COLS)] + self.rows()
        w = [max(len(r[c]) for r in rows) for c in range(len(self._COLS))]
        line = lambda r: "  ".join(x.rjust(w[c]) if c else x.ljust(w[c])  # noqa: E731
                                   for c, x in enumerate(r))
        out = [f"latency ms from the scheduled time; deadline {self.deadline_ms:g} ms; "
               f"{self.config.get('transport', '?')} {self.config.get('mode', '?')} "
               f"late={self.config.get('late', '?')}", line(rows[0]),
               "  ".join("-" * x for x in w)]
        out += [line(r) for r in rows[1:]]
        out.append(self._verdict())
        out += [f"warning: {x}" for x in self.warnings]
        return "\n".join(out)

    def _verdict(self) -> str:
        k = self.knee
        if not self.steps:
            return "no load step ran"
        if k is None:
            v = f"no knee: every step kept up (max {self.max_sustained_fps():g} frames/s)"
        else:
            s = self.steps[k]
            why = []
            if s["latency_ms"]["p99"] is None or s["latency_ms"]["p99"] > self.deadline_ms:
                why.append(f"p99 {_fmt(s['latency_ms']['p99'])} ms > {self.deadline_ms:g} ms")
            if s["achieved_fps"] < KNEE_ACHIEVED_RATIO * s["offered_fps"]:
                why.append(f"achieved {s['achieved_fps']:g} < 95% of offered "
                           f"{s['offered_fps']:g} frames/s")
            ms = self.max_sustained_fps()
            v = (f"knee at step {s['index']} ({s['vehicles']} vehicles x {s['rate_hz']:g} Hz): "
                 + "; ".join(why)
                 + (f"; max sustained {ms:g} frames/s" if ms is not None else ""))
        if self.stopped:
            v += f"\nstopped: {self.stopped}"
        return v

    def to_markdown(self, png_name: str | None = "load.png") -> str:
        c = self.config
        md = ["# VLDrive load test", "",
              f"- target: `{c.get('url')}` over **{c.get('transport')}**, mode **{c.get('mode')}**"
              f", late mode **{c.get('late')}**, churn {c.get('churn_per_s', 0):g} sessions/s",
              f"- deadline: {self.deadline_ms:g} ms (goodput = answers within it of their due "
              f"time)",
              f"- started {time.strftime('%Y-%m-%d %H:%M:%S UTC', time.gmtime(self.started_at))},"
              f" wall {self.wall_s:.1f} s", "",
              "## Result", "", self._verdict().replace("\n", "  \n"), ""]
        cols = list(self._COLS)
        md.append("| " + " | ".join(cols) + " |")
        md.append("|" + "|".join("---" if i < 2 else "---:" for i in range(len(cols))) + "|")
        for r in self.rows():
            md.append("| " + " | ".join(x.replace("|", "/") for x in r) + " |")
        md += ["", "Latency columns: ms from the scheduled time, nearest-rank percentiles. "
               "`errors`: failed requests by code (sent = ok + errors). `not sent`: due frames "
               "never sent, by reason (offered = sent + not sent). Server `queue`/`model`: "
               "medians of the timings the server reports. `gen lag`: time frames waited on "
               "the generator itself (`!`: it fell behind schedule).", ""]
        md += ["## Per step", "", "| step | sent | ok | rtt p50 / p99 (naive) | server total p50 |"
               " batch mean | sessions opened / failed / churned | loop lag p99 |",
               "|---|---:|---:|---:|---:|---:|---:|---:|"]
        for s in self.steps:
            r, g = s["rtt_ms"], s["generator"]
            ss = s["sessions"]
            md.append(f"| {s['index']} | {s['sent']} | {s['ok']} | {_fmt(r['p50'])} / "
                      f"{_fmt(r['p99'])} | {_fmt(s['server_ms'].get('total_p50_ms'))} | "
                      f"{_fmt(s['batch_size_mean'], 2)} | {ss['opened']} / {ss['failed']} / "
                      f"{ss['churned']} | {_fmt(g['loop_lag_p99_ms'])} |")
        md += ["", "## Semantics", "", self.semantics(), ""]
        if self.warnings:
            md += ["## Warnings", ""] + [f"- {w}" for w in self.warnings] + [""]
        if png_name:
            md += [f"![latency and throughput vs offered load]({png_name})", ""]
        return "\n".join(md)

    def write_png(self, path: Path) -> Path:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        steps, k, dl = self.steps, self.knee, self.deadline_ms
        x = [s["offered_fps"] for s in steps]
        fig, axes = plt.subplots(1, 3, figsize=(17, 5))
        ax = axes[0]
        for p, style in zip(PERCENTILES, ("o-", "s-", "^-", "D-", "v-")):
            ys = [s["latency_ms"][_pkey(p)] for s in steps]
            ax.plot([a for a, b in zip(x, ys) if b is not None],
                    [b for b in ys if b is not None], style, label=_pkey(p), ms=4)
        ax.axhline(dl, color="red", ls="--", lw=1, label=f"deadline {dl:g} ms")
        ax.set_yscale("log")
        ax.set_xlabel("offered frames/s")
        ax.set_ylabel("latency from due time (ms)")
        ax.set_title("latency percentiles vs offered load")
        ax2 = axes[1]
        ax2.plot(x, [s["achieved_fps"] for s in steps], "o-", label="achieved")
        ax2.plot(x, [s["goodput_fps"] for s in steps], "s-", label=f"goodput (<= {dl:g} ms)")
        top = max(x + [1.0])
        ax2.plot([0, top], [0, top], "k:", lw=1, label="offered")
        ax2.set_xlabel("offered frames/s")
        ax2.set_ylabel("frames/s")
        ax2.set_title("throughput vs offered load")
        if k is not None:
            for a in (ax, ax2):
                a.axvline(x[k], color="orange", lw=2, alpha=0.7, label="knee")
        ax.legend(fontsize=8)
        ax2.legend(fontsize=8)
        ax3 = axes[2]
        ts, p50, p99, thr = [], [], [], []
        for s in steps:
            for b in s["series"]:
                ts.append(b["t"])
                p50.append(b["p50_ms"] if b["p50_ms"] is not None else float("nan"))
                p99.append(b["p99_ms"] if b["p99_ms"] is not None else float("nan"))
                thr.append(b["answers_per_s"])
        ax3.plot(ts, p50, "-", label="p50 (1 s)")
        ax3.plot(ts, p99, "-", label="p99 (1 s)")
        ax3.axhline(dl, color="red", ls="--", lw=1)
        ax3.set_yscale("log")
        ax3.set_xlabel("time (s)")
        ax3.set_ylabel("latency (ms)")
        ax3.set_title("over time (answers by arrival second)")
        for s in steps:
            ax3.axvline(s["t_start_s"], color="grey", lw=0.5)
        t3 = ax3.twinx()
        t3.plot(ts, thr, color="green", alpha=0.5, label="answers/s")
        t3.set_ylabel("answers/s")
        h1, l1 = ax3.get_legend_handles_labels()
        h2, l2 = t3.get_legend_handles_labels()
        ax3.legend(h1 + h2, l1 + l2, fontsize=8)
        fig.suptitle(f"VLDrive load: {self.config.get('transport')} {self.config.get('mode')}"
                     + ("" if k is None else f" — knee at {x[k]:g} frames/s"))
        fig.tight_layout()
        path = Path(path)
        fig.savefig(path, dpi=100)
        plt.close(fig)
        return path

    def write(self, directory) -> dict:
        """Write load.json, load.md and load.png into `directory` (created)."""
        d = Path(directory)
        d.mkdir(parents=True, exist_ok=True)
        paths = {"json": d / "load.json", "markdown": d / "load.md", "png": d / "load.png"}
        paths["json"].write_text(json.dumps(self.to_json(), indent=2) + "\n")
        self.write_png(paths["png"])
        paths["markdown"].write_text(self.to_markdown(paths["png"].name))
        return paths
