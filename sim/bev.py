"""Bird's-eye PNG of one driven route (matplotlib, Agg): the road map, the route, the driven
trajectory coloured by speed, the driver's predicted waypoints every 2 s, the points where the
navigator spoke, collisions (red ×) and off-lane stretches (orange)."""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np

__all__ = ["save_route_png", "model_to_world"]


def model_to_world(wp, x: float, y: float, heading: float) -> np.ndarray:
    """Model-frame waypoints (x right, forward = −y) → world points for the pose (x, y, h)."""
    wp = np.asarray(wp, dtype=np.float64)
    fwd, right = -wp[:, 1], wp[:, 0]
    ch, sh = math.cos(heading), math.sin(heading)
    return np.stack([x + fwd * ch - right * sh, y + fwd * sh + right * ch], 1)


def save_route_png(sim, result, path, every: int = 20) -> Path:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    path = Path(path)
    hist = sim.history
    route = sim.route.points
    traj = np.array([[h.x, h.y] for h in hist] + [list(map(float, sim.ego.position))])
    pts = np.concatenate([route, traj])
    lo, hi = pts.min(0) - 15.0, pts.max(0) + 15.0
    span = max(hi - lo)
    mid = (lo + hi) / 2
    lo, hi = mid - span / 2, mid + span / 2
    w = sim.world
    fig, ax = plt.subplots(figsize=(7, 7), dpi=100)
    ax.imshow(w.rgb, extent=w.extent, interpolation="nearest")
    ax.plot(route[:, 0], route[:, 1], "--", color="#3060ff", lw=1.5, label="route")
    if len(hist):
        sp = np.array([h.speed for h in hist])
        sc = ax.scatter(traj[:-1, 0], traj[:-1, 1], c=sp, s=6, cmap="viridis", zorder=3,
                        label="driven")
        fig.colorbar(sc, ax=ax, fraction=0.035, pad=0.02, label="speed (m/s)")
        off = []
        for i in range(1, len(traj) - 1):
            if not _on(sim, hist, i):
                off.append(traj[i])
        if off:
            off = np.array(off)
            ax.scatter(off[:, 0], off[:, 1], s=10, color="orange", zorder=4, label="off lane")
        shown = False
        for i in range(0, len(hist), every):
            h = hist[i]
            if h.waypoints is None:
                continue
            ww = model_to_world(h.waypoints, h.x, h.y, h.heading)
            ax.plot(ww[:, 0], ww[:, 1], "o-", color="#ff40ff", ms=2.5, lw=1, zorder=5,
                    label=None if shown else "predicted waypoints")
            shown = True
    for k, sp in enumerate(sim.spoken):
        i = min(sp["step"], len(traj) - 1)
        color = {"navigation": "white", "misleading": "red", "restore": "white",
                 "notice": "yellow"}.get(sp["kind"], "white")
        ax.annotate(str(k + 1), traj[i], color=color, fontsize=7, zorder=6,
                    xytext=(4, 4), textcoords="offset points")
    for inf in result.infractions:
        if inf.kind.startswith("collision"):
            ax.plot(*inf.position, "x", color="red", ms=12, mew=3, zorder=7)
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(hi[1], lo[1])                    # highway-env's y points down
    ax.set_aspect("equal")
    ax.legend(loc="lower left", fontsize=7)
    ax.set_title(f"{result.scenario} seed {result.seed}: RC {result.rc:.1f}  "
                 f"IS {result.is_:.3f}  DS {result.ds:.1f}  ({result.reason})", fontsize=9)
    text = "\n".join(f"{k + 1}. [{sp['kind']}] {sp['text']}" for k, sp in
                     enumerate(sim.spoken[:8]))
    fig.text(0.02, 0.005, text, fontsize=6.5, va="bottom")
    fig.subplots_adjust(bottom=0.05 + 0.018 * min(len(sim.spoken), 8))
    fig.savefig(path)
    plt.close(fig)
    return path


def _on(sim, hist, i) -> bool:
    return sim.on_lane_at((hist[i].x, hist[i].y), hist[i].heading)
