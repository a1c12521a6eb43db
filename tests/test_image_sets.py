"""Each image's package set, installed the way the Dockerfile installs it, runs its entry point.

For each image (server, client) the test reads the Dockerfile's build stage, replays its COPY
instructions from this checkout (minus .dockerignore) into a scratch directory standing for the
stage's WORKDIR, creates a fresh virtual environment as the stage does, and runs the stage's one
install command (`scripts/image-install.sh server|client`) there, with the stage's ENV. A build
stage holding any other RUN fails the test: what the image needs goes into the script, where
this test runs it too, so the Dockerfile, the script and pyproject.toml's extras cannot drift
apart. Then, outside the checkout and without PYTHONPATH: `vldrive serve --help` and the image's
serve command (ready, drained on SIGTERM) in the server set; `vldrive-sim load --help` in the
client set, which must hold no torch.

The one difference from a Docker build: TORCH_INDEX_URL (the server stage's ARG, the PyTorch CPU
index) is left empty, so torch==2.13.0 comes from pip's configured index, which here is a local
mirror holding the same CPU wheel; pip installs offline from it.

Cache: a cold server set takes about a minute to install here (torch's wheel is most of it),
the client set under half of that. The built environments are kept in .cache/image-sets/ (git-
and docker-ignored), one per image, keyed by a hash of what decides the package set (Dockerfile,
the install script, pyproject.toml, the Python version, pip's index settings). Every run still
replays the COPYs and runs the whole script into that environment: the project itself is always
re-installed from the current tree (`--force-reinstall`), and the dependency installs find their
requirements satisfied, so a warm run costs seconds. A changed key starts from an empty
environment. VLDRIVE_TEST_IMAGE_CACHE=0 builds into a temporary directory instead (what CI gets
from a fresh checkout anyway).
"""
from __future__ import annotations

import fcntl
import hashlib
import os
import shlex
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

from container_helpers import (
    DOCKERFILE, INSTALL_SCRIPT, REPO, copy_args, image_command, image_env, replay_copies, serve_then_sigterm,
    stage_args, stage_name, stage_named, stages, two_ports,
)

# image -> (build stage, runtime stage)
IMAGES = {"server": ("server-build", "server"), "client": ("client-build", "client")}
VENV_IN_IMAGE = "/opt/venv"
CACHE = REPO / ".cache" / "image-sets"
# what pip reads to find packages: a different index can resolve a different set
PIP_SETTINGS = ("PIP_INDEX_URL", "PIP_EXTRA_INDEX_URL", "PIP_FIND_LINKS", "PIP_CONSTRAINT")
# distributions of the server side that must not be in the client set, and the reverse
SERVER_ONLY = {"torch", "safetensors", "tokenizers", "numba", "fastapi", "uvicorn",
               "grpcio-reflection", "prometheus-client"}
CLIENT_ONLY = {"highway-env", "gymnasium", "pygame-ce", "matplotlib", "httpx"}
INSTALL_TIMEOUT_S = 1200


def _clean_env() -> dict[str, str]:
    """This process's environment without what would let the checkout or this test's own
    environment leak into the image's: no PYTHONPATH (the tests run with the checkout on it),
    no active virtual environment, no VLDRIVE_ settings."""
    drop = {"PYTHONPATH", "PYTHONHOME", "PYTHONSTARTUP", "VIRTUAL_ENV", "PYTHONUSERBASE"}
    return {k: v for k, v in os.environ.items() if k not in drop and not k.startswith("VLDRIVE_")}


def _venv_env(venv: Path, extra: dict[str, str] | None = None) -> dict[str, str]:
    env = _clean_env()
    env.update(extra or {})
    env["PATH"] = f"{venv / 'bin'}{os.pathsep}{os.environ.get('PATH', '')}"
    env["VIRTUAL_ENV"] = str(venv)
    return env


def _plan(image: str) -> tuple[list[tuple[str, str]], dict[str, str], list[str]]:
    """The build stage, the environment its install runs with, and its install command, after
    checking that the stage does nothing this test does not repeat."""
    build, _ = IMAGES[image]
    stage = stage_named(DOCKERFILE.read_text(), build)
    env: dict[str, str] = {}
    install: list[str] | None = None
    venv_made = False
    for word, args in stage:
        if word in ("FROM", "WORKDIR", "COPY", "ARG", "LABEL"):
            continue                       # COPYs are replayed; ARGs below
        if word == "ENV":
            env.update(image_env([(word, args)]))
        elif word == "RUN":
            argv = shlex.split(args)
            if argv == ["python", "-m", "venv", VENV_IN_IMAGE]:
                venv_made = True
            elif argv[:1] == [INSTALL_SCRIPT] and install is None:
                assert venv_made, f"{build}: the venv must exist before {INSTALL_SCRIPT} runs"
                install = argv
            else:
                pytest.fail(f"stage {build}: `RUN {args}` is not repeated by this test; put "
                            f"what the image needs into {INSTALL_SCRIPT} (which it runs)")
        else:
            pytest.fail(f"stage {build}: {word} is not replayed by this test")
    assert install == [INSTALL_SCRIPT, image], f"{build} should RUN {INSTALL_SCRIPT} {image}"
    assert venv_made, f"{build} should RUN python -m venv {VENV_IN_IMAGE}"
    path = env.pop("PATH", "")
    assert path.startswith(f"{VENV_IN_IMAGE}/bin:"), f"{build}: ENV PATH puts the venv first"
    args = stage_args(stage)
    # the one difference from a Docker build (module docstring): pip's configured index
    if "TORCH_INDEX_URL" in args:
        env["TORCH_INDEX_URL"] = ""
    return stage, env, install


def _cache_key(image: str) -> str:
    h = hashlib.sha256()
    for part in (image, sys.version, DOCKERFILE.read_bytes(), (REPO / INSTALL_SCRIPT).read_bytes(),
                 (REPO / "pyproject.toml").read_bytes(),
                 repr([(k, os.environ.get(k)) for k in PIP_SETTINGS])):
        h.update(part if isinstance(part, bytes) else part.encode())
        h.update(b"\0")
    return h.hexdigest()[:16]


def _install(image: str, venv: Path, src: Path, log: Path) -> float:
    """Replay the build stage into `src` and run its install into `venv`; seconds taken."""
    stage, env, install = _plan(image)
    replay_copies(stage, src)
    if not (venv / "bin" / "python").exists():
        # as the stage does (`python -m venv`), with this interpreter's base Python
        subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True, env=_clean_env(),
                       timeout=300)
    t0 = time.monotonic()
    with open(log, "wb") as out:
        r = subprocess.run(install, cwd=src, env=_venv_env(venv, env), stdout=out,
                           stderr=subprocess.STDOUT, timeout=INSTALL_TIMEOUT_S)
    took = time.monotonic() - t0
    assert r.returncode == 0, (f"{' '.join(install)} failed ({r.returncode}) after {took:.0f} s:\n"
                               + log.read_text(errors="replace")[-6000:])
    return took


def _image_set(image: str, tmp_path_factory) -> Path:
    """The virtual environment holding that image's package set, installed as its stage does."""
    scratch = tmp_path_factory.mktemp(f"image-{image}")
    if os.environ.get("VLDRIVE_TEST_IMAGE_CACHE", "1") == "0":
        venv = scratch / "venv"
        took = _install(image, venv, scratch / "src", scratch / "install.log")
        print(f"\n[{image} set] fresh install: {took:.0f} s")
        return venv
    CACHE.mkdir(parents=True, exist_ok=True)
    key = _cache_key(image)
    entry = CACHE / f"{image}-{key}"
    with open(CACHE / f"{image}.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)          # two test runs in one checkout take turns
        for old in CACHE.glob(f"{image}-*"):
            if old != entry and old.is_dir():     # an older key's environment: not needed again
                shutil.rmtree(old, ignore_errors=True)
        complete = entry / "complete"
        if not complete.exists():                 # never finished a first install: start over
            shutil.rmtree(entry, ignore_errors=True)
            entry.mkdir(parents=True)
        venv = entry / "venv"
        warm = complete.exists()
        took = _install(image, venv, scratch / "src", scratch / "install.log")
        if not warm:
            complete.write_text(f"first install {took:.0f} s\n")
    print(f"\n[{image} set] {'cached environment' if warm else 'fresh install'}: {took:.0f} s"
          f" ({entry.relative_to(REPO)})")
    return venv


@pytest.fixture(scope="module")
def server_set(tmp_path_factory) -> Path:
    return _image_set("server", tmp_path_factory)


@pytest.fixture(scope="module")
def client_set(tmp_path_factory) -> Path:
    return _image_set("client", tmp_path_factory)


def _run(venv: Path, argv: list[str], cwd: Path, **kw) -> subprocess.CompletedProcess:
    exe = venv / "bin" / argv[0]
    return subprocess.run([str(exe), *argv[1:]], cwd=cwd, env=_venv_env(venv, kw.pop("env", None)),
                          capture_output=True, text=True, timeout=kw.pop("timeout", 120), **kw)


def _distributions(venv: Path, cwd: Path) -> set[str]:
    code = ("import importlib.metadata as m, re\n"
            "print('\\n'.join(sorted({re.sub(r'[-_.]+', '-', d.metadata['Name']).lower()"
            " for d in m.distributions()})))")
    r = _run(venv, ["python", "-c", code], cwd)
    assert r.returncode == 0, r.stderr
    return set(r.stdout.split())


def _importable(venv: Path, cwd: Path, module: str) -> bool:
    r = _run(venv, ["python", "-c", f"import importlib.util, sys; "
                                    f"sys.exit(0 if importlib.util.find_spec({module!r}) else 3)"], cwd)
    assert r.returncode in (0, 3), r.stderr
    return r.returncode == 0


def _help(venv: Path, argv: list[str], flags: tuple[str, ...], cwd: Path) -> None:
    r = _run(venv, argv, cwd)
    assert r.returncode == 0, f"{' '.join(argv)}:\n{r.stdout}\n{r.stderr}"
    for flag in flags:
        assert flag in r.stdout, f"{' '.join(argv)} does not offer {flag}:\n{r.stdout}"


def test_client_set_runs_vldrive_sim_load_help(client_set, tmp_path):
    _help(client_set, ["vldrive-sim", "load", "--help"], ("--url", "--vehicles", "--rate"), tmp_path)


def test_client_set_has_no_torch(client_set, tmp_path):
    """Exactly its dependencies: no torch, nothing else of the server's, no server packages."""
    dists = _distributions(client_set, tmp_path)
    assert {"vldrive", "grpcio", "grpcio-status", "protobuf"} <= dists, sorted(dists)
    assert "torch" not in dists, "the client set installs torch"
    assert not _importable(client_set, tmp_path, "torch")
    assert not dists & SERVER_ONLY, f"server dependencies in the client set: {dists & SERVER_ONLY}"
    for pkg in ("vldrive", "service", "apps"):           # not copied into the client image
        assert not _importable(client_set, tmp_path, pkg), f"{pkg} is in the client set"
    assert _importable(client_set, tmp_path, "sim")
    assert _importable(client_set, tmp_path, "wire.v1.policy_pb2")


def test_server_set_runs_vldrive_serve_help(server_set, tmp_path):
    _help(server_set, ["vldrive", "serve", "--help"], ("--http-port", "--grpc-port"), tmp_path)
    # the commands that need the simulator are listed and say so, without a traceback
    r = _run(server_set, ["vldrive", "drive", "--scenario", "all"], tmp_path)
    assert r.returncode == 2, r.stdout + r.stderr
    assert "vldrive drive needs the 'sim' package" in r.stderr and "Traceback" not in r.stderr


def test_server_set_holds_no_client_side(server_set, tmp_path):
    """Exactly its dependencies: the CPU torch build, the base set, nothing of the simulator's."""
    dists = _distributions(server_set, tmp_path)
    assert {"vldrive", "torch", "grpcio", "grpcio-status", "protobuf"} <= dists, sorted(dists)
    assert not dists & CLIENT_ONLY, f"simulator dependencies in the server set: {dists & CLIENT_ONLY}"
    assert not _importable(server_set, tmp_path, "sim"), "sim/ is in the server set"
    r = _run(server_set, ["python", "-c", "import torch; print(torch.__version__, torch.version.cuda)"],
             tmp_path)
    assert r.returncode == 0 and r.stdout.split() == ["2.13.0+cpu", "None"], r.stdout + r.stderr


def test_server_set_runs_the_image_command(server_set, tmp_path):
    """The server image's ENTRYPOINT + CMD from the server set, on the default model the image
    ships: ready, then drained on SIGTERM."""
    venv = server_set
    final = stages(DOCKERFILE.read_text())[-1]
    assert stage_name(final) == IMAGES["server"][1]
    cmd = image_command(final)
    http_port, grpc_port = two_ports()
    args = list(cmd[1:])
    args[args.index("--http-port") + 1] = str(http_port)
    args[args.index("--grpc-port") + 1] = str(grpc_port)
    env = {k: v for k, v in image_env(final).items() if k != "PATH"}
    # the default model the image ships, from where the stage copies it (the same directory)
    shipped = [srcs for word, a in final if word == "COPY"
               for flags, srcs, dest in [copy_args(a)]
               if "from" not in flags and dest == env["VLDRIVE_DEFAULT_CHECKPOINT"]]
    assert shipped == [["checkpoints/vldrive-mini"]], \
        f"the server stage should COPY the default model to {env['VLDRIVE_DEFAULT_CHECKPOINT']}"
    env["VLDRIVE_DEFAULT_CHECKPOINT"] = str(REPO / shipped[0][0])
    env["VLDRIVE_API_KEY"] = "image-test-key"      # 0.0.0.0 needs a key (or an explicit opt-out)
    log = tmp_path / "server.log"
    serve_then_sigterm([str(venv / "bin" / cmd[0]), *args], tmp_path, _venv_env(venv, env),
                       http_port, grpc_port, log)
    assert f"loaded checkpoint {env['VLDRIVE_DEFAULT_CHECKPOINT']}" in log.read_text(), \
        log.read_text()[-3000:]
