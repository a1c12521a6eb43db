"""Merge collected datasets into one by hard links: nothing is copied, decoded or encoded again.

    python -m apps.data.merge DEST SRC [SRC ...]

Training reads one dataset root (`vldrive train --data`). To train on expert routes plus DAgger
routes collected apart (`vldrive collect --policy-checkpoint`), DEST gets every route directory
of ours (those with ``collect_entries.json``) from each SRC as hard links, and so do the
routes' frame-store and feature-cache directories under ``SRC/.vldrive``, so a training run on
DEST decodes and encodes only what no source has built yet (their keys are per route). Then
DEST's index and instruction lists are rebuilt from its routes (`collect.rebuild_lists`).

Hard links are safe here because nothing is written through them: every writer of a route's
files (collect, the frame store, the feature cache) builds a new directory beside it and swaps
it in, and the few files that are rewritten in place (``store.json``, ``cache.json``, the
per-route ``meta.json``) are copied, not linked. A route present in two sources with different
frames is an error that names it; the same route twice (same files) is taken once.
"""
from __future__ import annotations

import argparse
import filecmp
import os
import shutil
import sys

from .collect import ENTRIES_FILE, _ours, rebuild_lists

__all__ = ["merge_datasets"]

_CACHE_DIR = ".vldrive"


def _link_tree(src: str, dst: str) -> int:
    """Hard-link every file of src under dst (JSON files copied); → files linked."""
    n = 0
    for dp, _, fns in os.walk(src):
        rel = os.path.relpath(dp, src)
        out = os.path.normpath(os.path.join(dst, rel))
        os.makedirs(out, exist_ok=True)
        for fn in fns:
            a, b = os.path.join(dp, fn), os.path.join(out, fn)
            if os.path.exists(b):
                os.remove(b)
            if fn.endswith(".json"):
                shutil.copy2(a, b)
            else:
                os.link(a, b)
                n += 1
    return n


def _same_route(a: str, b: str) -> bool:
    with open(os.path.join(a, "measurements_all.json"), "rb") as f1, \
            open(os.path.join(b, "measurements_all.json"), "rb") as f2:
        return f1.read() == f2.read() and filecmp.cmp(
            os.path.join(a, ENTRIES_FILE), os.path.join(b, ENTRIES_FILE), shallow=False)


def merge_datasets(dest: str, sources: list[str]) -> dict:
    """Hard-link the routes (and their built caches) of every source into ``dest`` and rebuild
    its lists. → {"routes": n, "frames": n, "from": {source: routes taken}}."""
    if not sources:
        raise ValueError("sources: give at least one dataset to merge")
    dest = os.path.abspath(dest)
    taken: dict[str, str] = {}                       # route_path → the source it came from
    plan = []
    for src in sources:
        src = os.path.abspath(src)
        if src == dest:
            raise ValueError(f"sources: {src} is the destination")
        recs = _ours(src)
        if not recs:
            raise ValueError(f"sources: {src} holds no collected route")
        for rec in recs:
            rp = rec["route_path"]
            if rp in taken:
                if not _same_route(os.path.join(taken[rp], rp), os.path.join(src, rp)):
                    raise ValueError(f"sources: route {rp} differs between {taken[rp]} and "
                                     f"{src}")
                continue
            taken[rp] = src
            plan.append((src, rp, rec["n_frames"]))
    for src, rp, _ in plan:
        target = os.path.join(dest, rp)
        if os.path.isdir(target):
            if _same_route(os.path.join(src, rp), target):
                continue
            raise ValueError(f"dest: route {rp} already in {dest} with other frames")
        _link_tree(os.path.join(src, rp), target)
    # the routes' built caches: <src>/.vldrive/<cache>/<route_key>/ (per-route keys inside)
    from .frames import _route_key
    for src in {s for s, _, _ in plan}:
        cdir = os.path.join(src, _CACHE_DIR)
        if not os.path.isdir(cdir):
            continue
        mine = {_route_key(rp) for s, rp, _ in plan if s == src}
        for cache in sorted(os.listdir(cdir)):
            for rk in sorted(os.listdir(os.path.join(cdir, cache))):
                d = os.path.join(cdir, cache, rk)
                if rk in mine and os.path.isdir(d):
                    target = os.path.join(dest, _CACHE_DIR, cache, rk)
                    if not os.path.isdir(target):
                        _link_tree(d, target)
    rebuild_lists(dest)
    by_src: dict[str, int] = {}
    for s, _, _ in plan:
        by_src[s] = by_src.get(s, 0) + 1
    return {"routes": len(plan), "frames": sum(n for _, _, n in plan), "from": by_src}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("dest")
    p.add_argument("sources", nargs="+")
    a = p.parse_args(argv)
    try:
        r = merge_datasets(a.dest, a.sources)
    except (ValueError, OSError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(f"{a.dest}: {r['routes']} routes, {r['frames']} frames "
          f"({', '.join(f'{n} from {s}' for s, n in r['from'].items())})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
