"""vldrive.malloc: with freed memory kept, a big torch buffer allocated again and again soon
takes no page faults; glibc as it is maps (and faults in) every one afresh. (torch, not numpy:
numpy asks for transparent huge pages, which fault 512 times less.) Each case in its own process, since the
setting is per process and cannot be undone."""
from __future__ import annotations

import json
import os
import platform
import subprocess
import sys

import pytest

pytestmark = pytest.mark.skipif(platform.libc_ver()[0] != "glibc", reason="glibc only")

_CHILD = r"""
import json, resource, sys
from vldrive.malloc import keep_freed_memory, state
applied = keep_freed_memory() if sys.argv[1] == "keep" else False
import torch
def faults():
    return resource.getrusage(resource.RUSAGE_SELF).ru_minflt
counts = []
for _ in range(20):
    f0 = faults()
    a = torch.ones(16 << 20)        # 64 MiB of float32, every page touched
    del a
    counts.append(faults() - f0)
print(json.dumps({"applied": applied, "again": keep_freed_memory() if applied else None,
                  "state": state(), "faults": counts}))
"""


def _run(mode: str, **env) -> dict:
    out = subprocess.run([sys.executable, "-c", _CHILD, mode], capture_output=True, text=True,
                         check=True, env={**os.environ, **env},
                         cwd=os.path.dirname(os.path.dirname(__file__)))
    return json.loads(out.stdout)


def test_kept_memory_is_reused_without_page_faults():
    pages = (64 << 20) // os.sysconf("SC_PAGE_SIZE")
    default = _run("default")
    keep = _run("keep")
    assert default["state"] == "default" and not default["applied"]
    assert keep["applied"] and keep["again"] and keep["state"] == "keep"
    # glibc as it is: every 64 MiB buffer mmapped afresh, every page faulted in again
    assert min(default["faults"][1:]) > 0.9 * pages, default
    # kept: the heap grows while freed chunks do not yet fit torch's aligned requests (a few
    # buffers' worth), then every buffer reuses pages already faulted in
    assert keep["faults"][0] > 0.9 * pages, keep
    assert max(keep["faults"][-8:]) < 0.01 * pages, keep
    assert sum(f > 0.5 * pages for f in keep["faults"]) <= 12, keep


def test_opt_out_leaves_glibc_as_it_is():
    r = _run("keep", VLDRIVE_MALLOC="default")
    assert r["applied"] is False and r["state"] == "default (VLDRIVE_MALLOC=default)"
    assert min(r["faults"][1:]) > 0.9 * (64 << 20) // os.sysconf("SC_PAGE_SIZE")
