"""Python code generated from protos/vldrive/v1/policy.proto (proto package vldrive.v1).

The generated modules are build outputs (not committed): `make` generates them at set-up, the
Dockerfile at image build, and importing this package regenerates them when they are missing
or older than the .proto (a source checkout with grpcio-tools installed).

protoc names Python modules after the .proto's path (``vldrive/v1/policy.proto`` → package
``vldrive.v1``), while the stubs live in this torch-free package; `generate` runs protoc into a
scratch directory and rewrites the one cross-module import, so the descriptor keeps its
public name ``vldrive/v1/policy.proto`` (what reflection and other languages see).
"""
from __future__ import annotations

from pathlib import Path

_HERE = Path(__file__).resolve().parent
_ROOT = _HERE.parents[1]
_PROTO = _ROOT / "protos" / "vldrive" / "v1" / "policy.proto"
_OUT = _HERE / "policy_pb2.py"
_GENERATED = ("policy_pb2.py", "policy_pb2.pyi", "policy_pb2_grpc.py")


def generate(proto: Path = _PROTO, out_dir: Path = _HERE) -> None:
    import shutil
    import tempfile

    import grpc_tools
    from grpc_tools import protoc

    include = str(Path(grpc_tools.__file__).parent / "_proto")
    protos_root = proto.parents[2]
    with tempfile.TemporaryDirectory() as tmp:
        rc = protoc.main(["grpc_tools.protoc", f"-I{protos_root}", f"-I{include}",
                          f"--python_out={tmp}", f"--grpc_python_out={tmp}",
                          f"--pyi_out={tmp}", str(proto)])
        if rc != 0:
            raise RuntimeError(f"protoc failed ({rc}) on {proto}")
        for name in _GENERATED:
            text = (Path(tmp) / "vldrive" / "v1" / name).read_text()
            text = text.replace("from vldrive.v1 import", "from wire.v1 import")
            part = Path(tmp) / name
            part.write_text(text)
            shutil.move(str(part), str(Path(out_dir) / name))


if _PROTO.is_file() and (not _OUT.is_file() or _OUT.stat().st_mtime < _PROTO.stat().st_mtime):
    generate()
