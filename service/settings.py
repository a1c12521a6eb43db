"""Server settings: one dataclass, filled from defaults, then VLDRIVE_* environment variables,
then command-line flags (highest precedence)."""
from __future__ import annotations

import argparse
import os
from dataclasses import dataclass, fields


@dataclass
class ServerSettings:
    preset: str = "vldrive-mini"         # random weights: only with no checkpoint at all
    # a checkpoint directory; unset = the shipped default model (checkpoints/vldrive-mini,
    # built by `make model`) when present, else `preset` at random; "none" forces the preset
    checkpoint: str | None = None
    dtype: str = "fp32"
    host: str = "127.0.0.1"
    http_port: int = 8000
    grpc_port: int = 50051               # 0 disables gRPC
    # bearer token / X-API-Key / gRPC metadata; unset = open. Several keys separated by commas:
    # one per client, each the owner of the sessions it opens (others get 404 for them)
    api_key: str | None = None
    max_sessions: int = 256
    session_ttl_s: float = 300.0
    max_batch: int = 32
    max_wait_ms: float = 5.0             # how long the worker waits to fill a batch
    queue_size: int = 256                # pending steps; beyond this: 429 / RESOURCE_EXHAUSTED
    deadline_ms: float = 1000.0          # default step deadline (time to start the step)
    max_body_bytes: int = 32 * 1024 * 1024
    max_frame_window: int = 40           # per-session options are clamped to these limits
    max_lm_frame_stride: int = 8
    # Engine workers: threads that each take a batch off the queue and run the model on it,
    # concurrently (torch releases the GIL inside its ops). `threads` is each worker's torch
    # intra-op thread count. Defaults (0): one worker per core, 1 thread each — the model's
    # ops are too small to split across cores (a 2-thread worker spends its time in OpenMP
    # hand-offs, or spins against the transports with OMP_WAIT_POLICY=ACTIVE); measured in
    # bench/results/capacity.md. For a server sharing its cores: --workers 1 --threads 1.
    workers: int = 0                     # 0 = one per core
    threads: int = 0                     # 0 = cores ÷ workers
    warmup: bool = True
    # the encoder's inference fast path (vldrive.fast_encoder: folded BN, cropped LiDAR
    # convs, sort-free pillars; equal to the eager encoder up to float rounding)
    fast_encoder: bool = True
    seed: int = 0                        # random init of a preset without checkpoint
    log_level: str = "info"
    drain_timeout_s: float = 20.0
    # the session journal: redis://host:port/db. Unset: sessions live in this process only.
    # Set: every committed change is written there before its answer, and any replica sharing
    # the store rebuilds a session it does not hold (README: sessions that survive a replica)
    state_store: str | None = None
    state_snapshot_every: int = 32       # journal: a full snapshot every N versions, deltas between

    def resolved_workers(self) -> int:
        return self.workers if self.workers > 0 else (os.cpu_count() or 1)

    def resolved_threads(self) -> int:
        if self.threads > 0:
            return self.threads
        return max(1, (os.cpu_count() or 1) // self.resolved_workers())

    @classmethod
    def from_env(cls, env=None, base: "ServerSettings | None" = None) -> "ServerSettings":
        env = os.environ if env is None else env
        s = base or cls()
        for f in fields(cls):
            key = f"VLDRIVE_{f.name.upper()}"
            if key in env:
                setattr(s, f.name, _parse(f, env[key], key))
        return s

    @staticmethod
    def add_arguments(p: argparse.ArgumentParser) -> None:
        for f in fields(ServerSettings):
            flag = "--" + f.name.replace("_", "-")
            if f.type in ("bool", bool):
                p.add_argument(flag, dest=f.name, action=argparse.BooleanOptionalAction,
                               default=None)
            else:
                p.add_argument(flag, dest=f.name, default=None, type=_caster(f))

    @classmethod
    def from_args(cls, ns: argparse.Namespace, env=None) -> "ServerSettings":
        s = cls.from_env(env)
        for f in fields(cls):
            v = getattr(ns, f.name, None)
            if v is not None:
                setattr(s, f.name, v)
        s.validate()
        return s

    def validate(self) -> "ServerSettings":
        if self.dtype not in ("fp32", "bf16"):
            raise ValueError(f"dtype: must be fp32 or bf16, got {self.dtype!r}")
        if self.workers < 0 or self.threads < 0:
            raise ValueError("workers / threads: must be >= 0 (0 = automatic)")
        for name in ("max_sessions", "max_batch", "queue_size", "max_frame_window",
                     "max_lm_frame_stride", "max_body_bytes"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name}: must be >= 1, got {getattr(self, name)}")
        for name in ("session_ttl_s", "deadline_ms"):
            if getattr(self, name) <= 0:
                raise ValueError(f"{name}: must be > 0, got {getattr(self, name)}")
        if self.state_store is not None and self.state_store != "" and \
                not self.state_store.startswith(("redis://", "rediss://", "unix://")):
            raise ValueError(f"state_store: must be a redis://host:port/db URL, got "
                             f"{self.state_store!r}")
        if self.state_store == "":
            self.state_store = None
        if self.state_snapshot_every < 1:
            raise ValueError(f"state_snapshot_every: must be >= 1, got {self.state_snapshot_every}")
        if self.max_wait_ms < 0:
            raise ValueError(f"max_wait_ms: must be >= 0, got {self.max_wait_ms}")
        return self


def _caster(f):
    t = f.type if isinstance(f.type, str) else f.type.__name__
    if "int" in t:
        return int
    if "float" in t:
        return float
    return str


def _parse(f, raw: str, key: str):
    t = f.type if isinstance(f.type, str) else f.type.__name__
    if "bool" in t:
        if raw.lower() in ("1", "true", "yes", "on"):
            return True
        if raw.lower() in ("0", "false", "no", "off"):
            return False
        raise ValueError(f"{key}: expected a boolean, got {raw!r}")
    try:
        return _caster(f)(raw) if raw != "" or "None" not in t else None
    except ValueError:
        raise ValueError(f"{key}: cannot parse {raw!r}") from None
