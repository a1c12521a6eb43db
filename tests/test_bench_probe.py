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
