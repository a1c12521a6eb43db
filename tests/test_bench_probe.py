"""bench/instruction_probe.py's first branch of the roundabout: where the same seed's exit-1 and
exit-2 routes part, on the ring, before exit 1's exit lane ends."""
import numpy as np

from bench_helpers import load_bench
from sim.scenarios import make_scenario


def test_first_branch_is_where_exit_1_leaves_the_ring():
    ip = load_bench("instruction_probe")
    for seed in (0, 7):
        s = ip.first_branch_s(f"roundabout-exit-3/seed{seed:05d}")
        assert s == ip.first_branch_s(f"roundabout-exit-1/seed{seed:05d}")
        one = make_scenario("roundabout-exit-1", seed)
        three = make_scenario("roundabout-exit-3", seed)
        # on the ring, before exit 1's exit lane has ended
        assert one.info["s_ring"] < s < one.info["s_exit"]
        gap = lambda x: float(np.linalg.norm(one.route.point_at(x) - three.route.point_at(x)))
        assert gap(s - 1.0) <= 0.5 < gap(s + 5.0)
    assert ip.first_branch_s("intersection-left/seed00001") is None


def test_second_branch_is_where_exit_2_leaves_the_ring_after_the_first():
    ip = load_bench("instruction_probe")
    for seed in (0, 7):
        s1 = ip.branch_s(f"roundabout-exit-2/seed{seed:05d}", 1)
        s2 = ip.branch_s(f"roundabout-exit-2/seed{seed:05d}", 2)
        assert s1 == ip.first_branch_s(f"roundabout-exit-2/seed{seed:05d}")
        assert s2 == ip.branch_s(f"roundabout-exit-3/seed{seed:05d}", 2)
        two = make_scenario("roundabout-exit-2", seed)
        three = make_scenario("roundabout-exit-3", seed)
        assert s1 + 5.0 < s2 < two.info["s_exit"]
        gap = lambda x: float(np.linalg.norm(two.route.point_at(x) - three.route.point_at(x)))
        assert gap(s2 - 1.0) <= 0.5 < gap(s2 + 5.0)


def test_counterfactual_l1_scores_the_decision_frames_against_the_siblings_plan():
    ip = load_bench("instruction_probe")
    n, K = 40, 5
    target = np.zeros((n, K, 2), np.float32)                  # the route's own plan
    sib = np.zeros((30, K, 2), np.float32)
    sib[:, :, 0] = -4.0                                       # the sibling's plan: 4 m left
    valid = np.ones(n, bool)
    valid[29] = False                                         # a frame without full targets
    preds = {"roundabout-exit-1": target + 0.5,              # told its own: 0.5 off (x and y)
             "roundabout-exit-2": sib[[0]].repeat(n, 0) + np.array([1.0, 0.0], np.float32)}
    alts = [{"scenario": "roundabout-exit-2", "waypoints": sib.tolist()},
            {"scenario": "roundabout-exit-9", "waypoints": sib.tolist()}]   # no wording: out
    out = ip.counterfactual_l1(preds, target, valid, alts, "roundabout-exit-1", last=20)
    assert list(out) == ["roundabout-exit-2"]
    c = out["roundabout-exit-2"]
    assert c["frames"] == 19                                  # frames 10…29 less the invalid one
    assert abs(c["model"] - 0.5) < 1e-6                       # 1 m off in x, 0 in y
    assert abs(c["own_expert"] - 2.0) < 1e-6                  # 4 m in x, 0 in y
    assert abs(c["model_own"] - 0.5) < 1e-6


def test_ring_profile_bins_the_last_waypoints_lateral_by_route_position():
    ip = load_bench("instruction_probe")
    n, K = 6, 5
    rs = np.array([41.0, 44.0, 47.0, 50.0, 51.0, 200.0])     # bins 40, 40, 40, 47.5, 47.5, out
    target = np.zeros((n, K, 2), np.float32)
    target[:, -1, 0] = [1.0, 2.0, 3.0, -4.0, -6.0, 9.0]
    valid = np.array([True, True, False, True, True, True])  # frame 2 has no full targets
    pred = np.zeros((n, K, 2), np.float32)
    pred[:, -1, 0] = [0.5, 0.5, 7.0, 2.0, 4.0, 1.0]
    out = ip.ring_profile(rs, valid, target, {"roundabout-exit-2": pred})
    assert list(out) == ["40", "47.5"]
    assert out["40"] == {"frames": 2, "expert": 1.5, "roundabout-exit-2": 0.5}
    assert out["47.5"] == {"frames": 2, "expert": -5.0, "roundabout-exit-2": 3.0}
