"""Python code generated from protos/alpasim_grpc/v0/*.proto: AlpaSim's egodriver contract
(proto packages ``common``, ``nre.grpc.protos.sensorsim``, ``egodriver``).

Build outputs, like wire/v1's: `make` generates them at set-up, the Dockerfile at image build,
and importing this package regenerates them when they are missing or older than a .proto.

protoc names the modules after the .protos' paths (``alpasim_grpc/v0/common.proto`` → package
``alpasim_grpc.v0``); `generate` runs it into a scratch directory and rewrites those imports to
this package, so the descriptors keep their public names ``alpasim_grpc/v0/*.proto``. That
matters beyond reflection: carla-driver-interface registers the same three files in the same
process-wide descriptor pool, which accepts a second registration only if it is identical —
tests/test_egodriver.py checks that ours are, byte for byte.
"""
from __future__ import annotations

from pathlib import Path

_HERE = Path(__file__).resolve().parent
_ROOT = _HERE.parents[1]
_PROTO_DIR = _ROOT / "protos" / "alpasim_grpc" / "v0"
_NAMES = ("common", "sensorsim", "egodriver")
_PROTOS = tuple(_PROTO_DIR / f"{n}.proto" for n in _NAMES)
_GENERATED = tuple(f"{n}{suffix}" for n in _NAMES
                   for suffix in ("_pb2.py", "_pb2.pyi", "_pb2_grpc.py"))


def generate(out_dir: Path = _HERE) -> None:
    from wire.protoc import compile_into
    compile_into(_PROTOS, _PROTO_DIR.parents[1], "alpasim_grpc.v0", "wire.egodriver",
                 _GENERATED, out_dir)


def _stale() -> bool:
    newest = max(p.stat().st_mtime for p in _PROTOS)
    return any(not (_HERE / n).is_file() or (_HERE / n).stat().st_mtime < newest
               for n in _GENERATED)


if all(p.is_file() for p in _PROTOS) and _stale():
    generate()
