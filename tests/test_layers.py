"""The layering contract (pyproject's [tool.importlinter]) holds, and it can fail.

apps → service | sim → vldrive (model core) → wire; sim and wire torch-free. The second test
copies the packages into a scratch tree, adds one upward import to each of a few layers and
checks that lint-imports names the broken contract, so a contract that silently matches
nothing (a renamed package, a typo in a layer) is caught too.
"""
from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("apps", "service", "sim", "vldrive", "wire")
LINT = Path(sys.executable).with_name("lint-imports")


def _lint(cwd: Path) -> subprocess.CompletedProcess:
    # lint-imports analyses the packages importable from its working directory
    return subprocess.run([str(LINT), "--no-cache"], cwd=cwd, capture_output=True, text=True,
                          timeout=300, env={"PYTHONPATH": str(cwd), "PATH": "/usr/bin:/bin"})


def test_contracts_kept():
    r = _lint(ROOT)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "4 kept, 0 broken" in r.stdout


@pytest.mark.parametrize("module, line, broken", [
    ("vldrive/model.py", "import service.engine", "layers"),           # core → service
    ("service/rest.py", "import sim.client", "layers"),                # siblings independent
    ("wire/errors.py", "import vldrive.config", "layers"),             # wire is the bottom
    ("sim/client.py", "import torch", "stands on the wire package alone"),
    ("wire/instructions.py", "import numpy", "wire package is torch-free"),
    ("vldrive/lm.py", "import grpc", "knows no transport"),
])
def test_a_violation_is_caught(tmp_path, module, line, broken):
    for pkg in PACKAGES:
        shutil.copytree(ROOT / pkg, tmp_path / pkg,
                        ignore=shutil.ignore_patterns("__pycache__", "*.nb[ic]"))
    shutil.copy(ROOT / "pyproject.toml", tmp_path / "pyproject.toml")
    target = tmp_path / module
    target.write_text(target.read_text() + f"\n{line}  # injected by the test\n")
    r = _lint(tmp_path)
    assert r.returncode != 0, r.stdout
    out = r.stdout
    assert " 0 broken" not in out, out
    section = out.split("Broken contracts", 1)[1]
    assert broken in section, section
    assert module.removesuffix(".py").replace("/", ".") in section, section


def test_readme_map_matches_the_tree():
    # every module of the five packages is named in the README's map, and every path the map
    # names exists: the map cannot drift from the tree
    import re
    readme = (ROOT / "README.md").read_text()
    section = readme.split("## The map", 1)[1].split("\n## ", 1)[0]
    rows = [line for line in section.splitlines() if line.startswith("| `")]
    named: set[str] = set()
    for row in rows:
        cell = row.split("|")[1]
        paths = re.findall(r"`([^`]+)`", cell)
        base = paths[0].rsplit("/", 1)[0] if "/" in paths[0].rstrip("/") else ""
        for i, p in enumerate(paths):
            full = p if (i == 0 or "/" in p) else f"{base}/{p}"
            assert (ROOT / full).exists(), f"README map names {full}, which does not exist"
            named.add(full.rstrip("/"))
    for pkg in PACKAGES:
        for f in sorted((ROOT / pkg).rglob("*.py")):
            rel = f.relative_to(ROOT).as_posix()
            # generated stubs (wire/v1/, wire/egodriver/) are named by their directory
            if f.name == "__init__.py" or "/v1/" in rel or rel.startswith("wire/egodriver/"):
                continue
            assert rel in named, f"{rel} is missing from the README's map"
