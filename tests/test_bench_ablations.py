"""bench/ablations.py's pooling over training seeds: a row is the mean ± std over training seeds
of each run's mean over the suite seeds, every run's own mean is shown, and a single training
seed keeps the old table (its runs in WORK/VARIANT, reused as they are)."""
from __future__ import annotations

import os
import statistics

import pytest

from bench_helpers import load_bench


@pytest.fixture(scope="module")
def ab():
    return load_bench("ablations")


def _args(ab, tmp_path, *extra):
    import argparse
    ns = argparse.Namespace(data="d", encoder="enc", work=str(tmp_path), recipe="mini-lm",
                            steps=None, train_args="", train_threads=0, jobs=2,
                            jobs_while_training=1, variants=["full", "ccdp"], splits=["tiny"],
                            seeds=[3, 4], out=str(tmp_path / "out"), report_only=True,
                            notes=None, train_seeds=[0], title=None)
    for k, v in extra:
        setattr(ns, k, v)
    return ns


def _row(ds):
    return {"model": {"ds": ds, "rc": ds + 10, "is": 0.8, "routes": 4, "completed": 2,
                      "collisions": 1, "turn_match": 0.5, "turn_routes": 2}}


def _table_row(md: str, label: str) -> list[str]:
    line = next(x for x in md.splitlines() if x.startswith(f"| {label} "))
    return [c.strip() for c in line.strip("|").split("|")]


def test_run_names_keep_seed_zero_bare_and_train_with_their_seed(ab, tmp_path):
    args = _args(ab, tmp_path, ("train_seeds", [0, 2]))
    assert ab.runs_of(args, "full") == ["full", "full-s2"]
    cmd = ab.train_cmd(args, "ccdp-s2")
    assert cmd[cmd.index("--out") + 1] == os.path.join(str(tmp_path), "ccdp-s2")
    assert cmd[cmd.index("--seed") + 1] == "2"
    assert cmd[cmd.index("--ablate") + 1] == "ccdp"
    cmd0 = ab.train_cmd(args, "full")
    assert cmd0[cmd0.index("--seed") + 1] == "0" and "--ablate" not in cmd0


def test_several_training_seeds_pool_over_runs(ab, tmp_path):
    args = _args(ab, tmp_path, ("train_seeds", [0, 1]))
    res = {"expert": {"tiny": {"3": {"ds": 100.0}, "4": {"ds": 100.0}}},
           "eval": {"full": {"tiny": {"3": _row(80.0), "4": _row(90.0)}},       # run mean 85
                    "full-s1": {"tiny": {"3": _row(60.0), "4": _row(70.0)}},    # run mean 65
                    "ccdp": {"tiny": {"3": _row(50.0)}}}}                        # s1 not run
    md = ab.report(args, res)
    full = _table_row(md, "VLDrive (full)")
    assert full[1] == f"75.0 ± {statistics.pstdev([85.0, 65.0]):.1f}"   # not over all 4 runs
    assert full[2] == "85.0 / 65.0"
    assert full[5] == "0.75 ± 0.10"               # model / expert, pooled the same way
    assert full[6] == "8/16" and full[7] == "4"   # counts over every run and seed
    ccdp = _table_row(md, "w/o CCDP (ccdp (seeds 3 only); ccdp-s1 (not run))")
    assert ccdp[1] == "50.0 ± 0.0" and ccdp[2] == "50.0 / –"
    assert "Ordering by DS here: VLDrive (full) > w/o CCDP" in md
    assert "| · training seed 1 |" not in md                 # no by_scenario in these rows


def test_scenario_table_has_each_training_runs_row(ab, tmp_path):
    args = _args(ab, tmp_path, ("train_seeds", [0, 1]), ("variants", ["full"]))
    def row(ds, hw):
        r = _row(ds)
        r["model"]["by_scenario"] = {"highway": {"ds": hw}}
        return r
    res = {"eval": {"full": {"tiny": {"3": row(80.0, 90.0), "4": row(90.0, 70.0)}},
                    "full-s1": {"tiny": {"3": row(60.0, 10.0)}}}}
    md = ab.report(args, res)
    assert "| VLDrive (full) | 56.7 |" in md                  # over all three runs' routes
    assert "| · training seed 0 | 80.0 |" in md and "| · training seed 1 | 10.0 |" in md


def test_the_header_names_the_training_seed_of_a_single_run(ab, tmp_path):
    args = _args(ab, tmp_path, ("train_seeds", [1]))
    md = ab.report(args, {"eval": {"full-s1": {"tiny": {"3": _row(70.0)}}}})
    assert "--seed 1 " in md and "--seed 0 " not in md and "--out" not in md.split("\n")[2]
    assert _table_row(md, "VLDrive (full) (full-s1 (seeds 3 only))")[1] == "70.0 ± 0.0"


def test_one_training_seed_is_the_table_over_suite_seeds(ab, tmp_path):
    args = _args(ab, tmp_path)
    res = {"eval": {"full": {"tiny": {"3": _row(80.0), "4": _row(90.0)}}}}
    md = ab.report(args, res)
    assert "DS per training seed" not in md
    assert _table_row(md, "VLDrive (full)")[1] == "85.0 ± 5.0"
