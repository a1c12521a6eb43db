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
_DOCS = "policy_pb2_docs.py"     # the .proto's comments by element name (the OpenAPI document's)


def generate(proto: Path = _PROTO, out_dir: Path = _HERE) -> None:
    from google.api import field_behavior_pb2    # googleapis-common-protos ships the .proto

    from wire.protoc import compile_into
    googleapis = str(Path(field_behavior_pb2.__file__).parents[2])   # holds google/api/*.proto
    fds = compile_into([proto], proto.parents[2], "vldrive.v1", "wire.v1", _GENERATED, out_dir,
                       includes=[googleapis], descriptor_set=True)
    (Path(out_dir) / _DOCS).write_text(_docs_module(fds))


def _docs_module(descriptor_set: bytes) -> str:
    """A module holding COMMENTS: full element name (vldrive.v1.StepRequest.frame_index) → the
    comment next to it in the .proto (generated Python descriptors carry no comments)."""
    from google.protobuf import descriptor_pb2

    fds = descriptor_pb2.FileDescriptorSet.FromString(descriptor_set)
    f = fds.file[0]
    names: dict[tuple, str] = {}

    def walk(msgs, prefix, path):
        for i, m in enumerate(msgs):
            name = f"{prefix}.{m.name}"
            names[(*path, i)] = name
            for j, fld in enumerate(m.field):
                names[(*path, i, 2, j)] = f"{name}.{fld.name}"
            walk(m.nested_type, name, (*path, i, 3))
    walk(f.message_type, f.package, (4,))
    for i, svc in enumerate(f.service):
        names[(6, i)] = f"{f.package}.{svc.name}"
        for j, rpc in enumerate(svc.method):
            names[(6, i, 2, j)] = f"{f.package}.{svc.name}.{rpc.name}"
    comments = {}
    for loc in f.source_code_info.location:
        name = names.get(tuple(loc.path))
        text = " ".join(x.strip() for x in (loc.leading_comments + loc.trailing_comments)
                        .splitlines() if x.strip())
        if name and text:
            comments[name] = text
    return ('"""Generated from protos/vldrive/v1/policy.proto by wire.v1.generate: its comments."""'
            f"\nCOMMENTS = {comments!r}\n")


if _PROTO.is_file() and (not _OUT.is_file() or _OUT.stat().st_mtime < _PROTO.stat().st_mtime):
    generate()
