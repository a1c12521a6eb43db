"""protoc for the wire package's generated stubs (wire/v1, wire/egodriver).

protoc names Python modules after a .proto's path (``vldrive/v1/policy.proto`` → package
``vldrive.v1``) while the stubs live in this package: `compile_into` runs protoc into a scratch
directory, rewrites the generated cross-module imports to the package the stubs land in, and
moves them there. The descriptors keep their public file names (what reflection, other
languages and other packages registering the same files see).
"""
from __future__ import annotations

import shutil
import tempfile
from pathlib import Path
from typing import Iterable, Sequence


def compile_into(protos: Sequence[Path], protos_root: Path, source_package: str,
                 target_package: str, names: Iterable[str], out_dir: Path, *,
                 includes: Sequence[str] = (), descriptor_set: bool = False) -> bytes | None:
    """Compile ``protos`` (under ``protos_root``) and put the generated ``names`` into
    ``out_dir`` with ``from <source_package> import`` rewritten to ``target_package``.
    With ``descriptor_set`` the FileDescriptorSet (with source info: the comments) is returned.
    """
    import grpc_tools
    from grpc_tools import protoc

    include = str(Path(grpc_tools.__file__).parent / "_proto")
    with tempfile.TemporaryDirectory() as tmp:
        args = ["grpc_tools.protoc", f"-I{protos_root}", f"-I{include}",
                *(f"-I{i}" for i in includes),
                f"--python_out={tmp}", f"--grpc_python_out={tmp}", f"--pyi_out={tmp}"]
        if descriptor_set:
            args += [f"--descriptor_set_out={tmp}/set.binpb", "--include_source_info"]
        rc = protoc.main([*args, *map(str, protos)])
        if rc != 0:
            raise RuntimeError(f"protoc failed ({rc}) on {', '.join(map(str, protos))}")
        generated = Path(tmp, *source_package.split("."))
        for name in names:
            text = (generated / name).read_text()
            text = text.replace(f"from {source_package} import", f"from {target_package} import")
            part = Path(tmp) / name
            part.write_text(text)
            shutil.move(str(part), str(Path(out_dir) / name))
        return Path(tmp, "set.binpb").read_bytes() if descriptor_set else None
