"""Shared by tests/test_containers.py and tests/test_image_sets.py: a small Dockerfile reader,
the .dockerignore rules, a replay of a build stage's COPYs, and the serve-then-SIGTERM check of
the server image's entry command."""
from __future__ import annotations

import json
import os
import re
import shlex
import shutil
import signal
import socket
import subprocess
import time
import urllib.error
import urllib.request
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
DOCKERFILE = REPO / "Dockerfile"
DOCKERIGNORE = REPO / ".dockerignore"
INSTALL_SCRIPT = "scripts/image-install.sh"     # what each build stage runs, relative to /src

Instruction = tuple[str, str]


# --- Dockerfile parsing -----------------------------------------------------------------------

def instructions(text: str) -> list[Instruction]:
    """(INSTRUCTION, arguments) per logical line: comments dropped, continuations joined."""
    out: list[Instruction] = []
    buf = ""
    for raw in text.splitlines():
        line = raw.strip()
        if not buf and (not line or line.startswith("#")):
            continue
        if buf and line.startswith("#"):        # comment lines inside a continuation
            continue
        if line.endswith("\\"):
            buf += line[:-1] + " "
            continue
        buf += line
        if buf.strip():
            word, _, rest = buf.strip().partition(" ")
            out.append((word.upper(), rest.strip()))
        buf = ""
    if buf.strip():
        word, _, rest = buf.strip().partition(" ")
        out.append((word.upper(), rest.strip()))
    return out


def stages(text: str) -> list[list[Instruction]]:
    """Instructions grouped by build stage; global ARGs before the first FROM are stage 0's."""
    out: list[list[Instruction]] = [[]]
    for ins in instructions(text):
        if ins[0] == "FROM" and out[-1] and any(i[0] == "FROM" for i in out[-1]):
            out.append([])
        out[-1].append(ins)
    return out


def stage_name(stage: list[Instruction]) -> str | None:
    """The `AS name` of a stage's FROM (lower-cased, as Docker treats it), or None."""
    for word, args in stage:
        if word == "FROM":
            toks = args.split()
            if len(toks) >= 3 and toks[-2].upper() == "AS":
                return toks[-1].lower()
            return None
    return None


def stage_named(text: str, name: str) -> list[Instruction]:
    found = [s for s in stages(text) if stage_name(s) == name]
    assert len(found) == 1, f"Dockerfile should have exactly one stage `AS {name}` ({len(found)})"
    return found[0]


def global_args(text: str) -> dict[str, str]:
    """ARG defaults declared before the first FROM."""
    out = {}
    for word, args in instructions(text):
        if word == "FROM":
            break
        if word == "ARG" and "=" in args:
            k, v = args.split("=", 1)
            out[k.strip()] = v.strip().strip('"')
    return out


def stage_args(stage: list[Instruction]) -> dict[str, str]:
    out = {}
    for word, args in stage:
        if word == "ARG":
            k, _, v = args.partition("=")
            out[k.strip()] = v.strip().strip('"')
    return out


def exec_form(args: str) -> list[str]:
    try:
        v = json.loads(args)
    except json.JSONDecodeError:
        pytest.fail(f"not exec (JSON array) form: {args!r}")
    assert isinstance(v, list) and all(isinstance(x, str) for x in v), args
    return v


def env_pairs(args: str) -> dict[str, str]:
    toks = shlex.split(args)
    if len(toks) >= 2 and "=" not in toks[0]:          # legacy `ENV KEY value`
        return {toks[0]: " ".join(toks[1:])}
    return dict(t.split("=", 1) for t in toks)


def last(stage: list[Instruction], word: str) -> str | None:
    vals = [a for w, a in stage if w == word]
    return vals[-1] if vals else None


def image_command(stage: list[Instruction]) -> list[str]:
    entry = last(stage, "ENTRYPOINT")
    cmd = last(stage, "CMD")
    assert entry is not None and cmd is not None, "a runtime stage needs ENTRYPOINT and CMD"
    return exec_form(entry) + exec_form(cmd)


def image_env(stage: list[Instruction]) -> dict[str, str]:
    env: dict[str, str] = {}
    for w, a in stage:
        if w == "ENV":
            env.update(env_pairs(a))
    return env


def copy_args(args: str) -> tuple[dict[str, str], list[str], str]:
    """COPY's (flags, sources, destination), shell or JSON form."""
    toks = exec_form(args) if args.lstrip().startswith("[") else shlex.split(args)
    flags = {}
    while toks and toks[0].startswith("--"):
        k, _, v = toks.pop(0)[2:].partition("=")
        flags[k] = v
    assert len(toks) >= 2, f"COPY needs a source and a destination: {args!r}"
    return flags, toks[:-1], toks[-1]


# --- .dockerignore ----------------------------------------------------------------------------

def dockerignore_patterns() -> list[str]:
    pats = []
    for ln in DOCKERIGNORE.read_text().splitlines():
        ln = ln.strip()
        if not ln or ln.startswith("#"):
            continue
        # an exception rule would need Docker's full precedence logic, which this replay lacks
        assert not ln.startswith("!"), f".dockerignore exception rules are not replayed: {ln!r}"
        pats.append(ln.strip("/"))
    return pats


def _pattern_regex(pattern: str) -> re.Pattern:
    """Docker's matching (Go filepath.Match plus `**`), anchored at the context root."""
    out, i = "", 0
    while i < len(pattern):
        c = pattern[i]
        if pattern.startswith("**/", i):
            out += "(?:.*/)?"
            i += 3
            continue
        if pattern.startswith("**", i):
            out += ".*"
            i += 2
            continue
        if c == "*":
            out += "[^/]*"
        elif c == "?":
            out += "[^/]"
        elif c == "[":
            j = pattern.index("]", i)
            out += "[" + pattern[i + 1:j] + "]"            # [^...] negates in both
            i = j
        else:
            out += re.escape(c)
        i += 1
    return re.compile(out + r"\Z")


def ignored(rel: str, patterns: list[str]) -> bool:
    """Whether the context path `rel` (posix, relative) is excluded: it or a parent matches."""
    parts = rel.split("/")
    regexes = [_pattern_regex(p) for p in patterns]
    return any(r.match("/".join(parts[:n])) for n in range(1, len(parts) + 1) for r in regexes)


def replay_copies(stage: list[Instruction], dest_root: Path) -> list[str]:
    """Copy what the stage's COPY instructions copy from the build context (this checkout,
    minus .dockerignore) into dest_root, which stands for the stage's WORKDIR. Returns the
    context paths copied, for messages."""
    patterns = dockerignore_patterns()
    workdir = None
    copied = []
    for word, args in stage:
        if word == "WORKDIR":
            workdir = args.strip()
        if word != "COPY":
            continue
        flags, srcs, dest = copy_args(args)
        assert "from" not in flags, f"a build stage copies from the context only: COPY {args}"
        assert workdir is not None, f"COPY before WORKDIR is not replayed: COPY {args}"
        assert not dest.startswith("/"), f"COPY to an absolute path is not replayed: {dest}"
        target = dest_root / dest
        for src in srcs:
            assert not re.search(r"[*?\[]", src), f"wildcard COPY sources are not replayed: {src}"
            src_path = REPO / src
            assert src_path.exists(), f"COPY source {src} is not in the checkout"
            rel_src = src_path.relative_to(REPO).as_posix()
            assert not ignored(rel_src, patterns), f"COPY source {src} is .dockerignore'd"
            if src_path.is_dir():
                for f in sorted(src_path.rglob("*")):
                    rel = f.relative_to(REPO).as_posix()
                    if f.is_dir() or ignored(rel, patterns):
                        continue
                    out = target / f.relative_to(src_path)
                    out.parent.mkdir(parents=True, exist_ok=True)
                    shutil.copy2(f, out)
                copied.append(rel_src + "/")
            else:
                out = target / src_path.name if (dest.endswith("/") or len(srcs) > 1) else target
                out.parent.mkdir(parents=True, exist_ok=True)
                shutil.copy2(src_path, out)
                copied.append(rel_src)
    return copied


# --- the server image's entry command ---------------------------------------------------------

def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def serve_then_sigterm(argv: list[str], cwd: Path, env: dict[str, str], http_port: int,
                       grpc_port: int, log: Path) -> None:
    """Start the server, wait for /readyz 200, check /livez and the gRPC port, send SIGTERM and
    require exit status 0 within 20 s (the drain)."""

    def output() -> str:
        return log.read_text(errors="replace")[-4000:]

    with open(log, "wb") as logf:
        proc = subprocess.Popen(argv, cwd=cwd, env=env, stdout=logf, stderr=subprocess.STDOUT,
                                stdin=subprocess.DEVNULL, start_new_session=True)
        try:
            deadline = time.monotonic() + 60
            ready = False
            while time.monotonic() < deadline:
                if proc.poll() is not None:
                    pytest.fail(f"server exited early ({proc.returncode}):\n{output()}")
                try:
                    with urllib.request.urlopen(f"http://127.0.0.1:{http_port}/readyz",
                                                timeout=2) as r:
                        if r.status == 200:
                            ready = True
                            break
                except (urllib.error.URLError, ConnectionError, TimeoutError):
                    pass
                time.sleep(0.25)
            assert ready, f"/readyz not 200 within 60 s:\n{output()}"

            with urllib.request.urlopen(f"http://127.0.0.1:{http_port}/livez", timeout=5) as r:
                assert r.status == 200
            with socket.create_connection(("127.0.0.1", grpc_port), timeout=5):
                pass                                        # gRPC listens on --grpc-port

            proc.send_signal(signal.SIGTERM)
            try:
                rc = proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                pytest.fail(f"server did not exit within 20 s of SIGTERM:\n{output()}")
            assert rc == 0, f"exit status {rc} after SIGTERM:\n{output()}"
        finally:
            # the server runs in its own process group: take down whatever is left of it
            try:
                os.killpg(proc.pid, signal.SIGKILL)
            except (ProcessLookupError, PermissionError):
                pass
            if proc.poll() is None:
                proc.wait(timeout=10)


def two_ports() -> tuple[int, int]:
    http_port, grpc_port = free_port(), free_port()
    while grpc_port == http_port:
        grpc_port = free_port()
    return http_port, grpc_port
