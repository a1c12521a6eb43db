"""`vldrive serve`: one process, one engine, one session store, REST and gRPC side by side.

SIGTERM / SIGINT drain: readiness goes false (REST /readyz 503, gRPC health NOT_SERVING), new
sessions are refused, queued and in-flight steps finish, then both servers stop and the
process exits 0. A second signal exits at once.
"""
from __future__ import annotations

import dataclasses
import logging
import threading

import torch
import uvicorn

from vldrive.checkpoint import load_checkpoint, parse_dtype
from vldrive.precision import describe, native_bf16
from vldrive.config import VLDriveConfig
from vldrive.model import VLDrive
from vldrive.tokenizer import default_tokenizer

from vldrive.config import default_checkpoint

from .engine import Engine
from .grpc_server import build_server, set_serving
from .metrics import Metrics
from .rest import create_app
from .settings import ServerSettings

log = logging.getLogger("vldrive.server")


def resolve_checkpoint(s: ServerSettings) -> str | None:
    """--checkpoint DIR; none given: the shipped default model (checkpoints/vldrive-mini) if
    present; ``--checkpoint none``: no checkpoint (the preset with random weights)."""
    if s.checkpoint and s.checkpoint.lower() == "none":
        return None
    return s.checkpoint or default_checkpoint()


def load_model(s: ServerSettings):
    return _load(s, resolve_checkpoint(s))


def _load(s: ServerSettings, ckpt: str | None):
    if ckpt:
        model, tok = load_checkpoint(ckpt, dtype=s.dtype)
        log.info("loaded checkpoint %s (%s, %s)", ckpt, model.cfg.name, s.dtype)
    else:
        torch.manual_seed(s.seed)
        model = VLDrive(VLDriveConfig.from_name(s.preset)).to(parse_dtype(s.dtype)).eval()
        tok = default_tokenizer()
        log.warning("no checkpoint: %s with RANDOM weights (seed %d); `make model` builds the "
                    "default model", s.preset, s.seed)
    if parse_dtype(s.dtype) == torch.bfloat16 and not native_bf16():
        # emulated bf16: a serving step 5.8x slower than fp32 there (bench/results/precision.md)
        log.warning("dtype bf16 on a CPU without bf16 arithmetic (%s): expect steps far "
                    "slower than --dtype fp32", describe())
    if s.fast_encoder:
        model.use_fast_encoder()
    return model, tok


def build_engine(s: ServerSettings) -> Engine:
    # publish the checkpoint actually loaded (GET /v1/model), not the flag
    # (resolved once: re-resolving the published None would load the default checkpoint,
    # which made `--checkpoint none` serve the shipped model)
    ckpt = resolve_checkpoint(s)
    s = dataclasses.replace(s, checkpoint=ckpt)
    model, tok = _load(s, ckpt)
    return Engine(model, tok, s, Metrics())


class _DrainingServer(uvicorn.Server):
    def __init__(self, config, on_signal):
        super().__init__(config)
        self._on_signal = on_signal
        self._signalled = False

    def handle_exit(self, sig, frame):
        if self._signalled:                      # second signal: stop now
            self.force_exit = True
            self.should_exit = True
            return
        self._signalled = True
        threading.Thread(target=self._on_signal, args=(self,), daemon=True).start()


def serve(s: ServerSettings) -> int:
    logging.basicConfig(level=getattr(logging, s.log_level.upper(), logging.INFO),
                        format="%(asctime)s %(levelname)s %(name)s %(message)s")
    # Only the engine worker runs torch in parallel. Each thread that runs a parallel torch op
    # gets an OpenMP team of its own; a team left behind by the main thread (model loading,
    # dtype conversion) measurably halved the worker's throughput (bf16: 102 vs 50 ms/step).
    # So the main thread stays single-threaded and the worker sets --threads for itself.
    torch.set_num_threads(1)
    engine = build_engine(s).start()
    grpc_server = hs = None
    if s.grpc_port:
        grpc_server, port, hs = build_server(engine, f"{s.host}:{s.grpc_port}")
        grpc_server.start()
        log.info("gRPC listening on %s:%d", s.host, port)

        def mark_ready():
            engine.ready.wait()
            if not engine.draining:
                set_serving(hs, True)
        threading.Thread(target=mark_ready, daemon=True).start()

    def drain(server: _DrainingServer):
        log.info("signal received: draining (timeout %.0f s)", s.drain_timeout_s)
        if hs is not None:
            set_serving(hs, False)
        clean = engine.drain(s.drain_timeout_s)
        log.info("drained%s; stopping", "" if clean else " (timeout)")
        if grpc_server is not None:
            grpc_server.stop(grace=2.0).wait(5.0)
        server.should_exit = True

    app = create_app(engine)
    config = uvicorn.Config(app, host=s.host, port=s.http_port, log_level=s.log_level,
                            access_log=False, timeout_graceful_shutdown=5)
    _DrainingServer(config, drain).run()
    engine.stop()
    return 0
