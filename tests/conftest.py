"""Settings every test process needs before torch is imported.

`make test` runs the suite in two processes (pytest-xdist, `-n 2 --dist loadfile`: a file's
tests stay in one process, so module fixtures such as the fleet, the image sets or a trained
checkpoint are built once). On the 2-core dev machine the serial suite kept the cores about half
busy (load average ~1.1: subprocess start-ups, servers waiting on each other, single-threaded
installs and simulators), so a second process fills the gaps.

Two processes each running 2-thread torch put four threads on two cores. With libgomp's
default wait policy a thread that finishes its share of a parallel region spins for the others,
which then cannot run: steps that take 1 s alone took 7 s beside another busy process
(scripts/make-model.sh's header). PASSIVE makes the waiting threads sleep. It is what the
`vldrive` command sets for itself (apps/cli.py), so the tests run torch the way it is served;
a value already in the environment wins.
"""
from __future__ import annotations

import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
