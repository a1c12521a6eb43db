"""Python code generated from protos/vldrive/v1/policy.proto (package vldrive.v1).

The generated modules are build outputs (not committed): `make` generates them at set-up, the
Dockerfile at image build, and importing this package regenerates them when they are missing
or older than the .proto (a source checkout with grpcio-tools installed).
"""
from __future__ import annotations

from pathlib import Path

_HERE = Path(__file__).resolve().parent
_ROOT = _HERE.parents[1]
_PROTO = _ROOT / "protos" / "vldrive" / "v1" / "policy.proto"
_OUT = _HERE / "policy_pb2.py"


def generate() -> None:
    from grpc_tools import protoc
    import grpc_tools

    include = str(Path(grpc_tools.__file__).parent / "_proto")
    rc = protoc.main(["grpc_tools.protoc", f"-I{_ROOT / 'protos'}", f"-I{include}",
                      f"--python_out={_ROOT}", f"--grpc_python_out={_ROOT}",
                      f"--pyi_out={_ROOT}", str(_PROTO)])
    if rc != 0:
        raise RuntimeError(f"protoc failed ({rc}) on {_PROTO}")


if _PROTO.is_file() and (not _OUT.is_file() or _OUT.stat().st_mtime < _PROTO.stat().st_mtime):
    generate()
