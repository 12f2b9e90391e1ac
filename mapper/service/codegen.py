"""Generate the Python stubs of the gRPC contract with grpcio-tools.

The contract lives in ``proto/mapper/v1/``; the generated modules are committed under
``mapper/service/proto_gen/`` and never edited by hand. Regenerate after changing a
``.proto``::

    python -m mapper.service.codegen

``tests/test_service_codegen.py`` regenerates into a temporary directory and fails when the
committed stubs are stale.

protoc is run from the ``proto/`` root, so each file keeps its public import path
(``mapper/v1/mapper.proto``): that is the name the descriptor pool, and therefore server
reflection, gives the file, and the name a client in another language loads. protoc would
then write the Python modules as ``mapper/v1/mapper_pb2.py`` importing ``mapper.v1``, which
is not a module of this package; the generated files are moved into ``proto_gen`` and their
module references rewritten to ``mapper.service.proto_gen`` (each rewrite must apply, or
generation fails, so a protoc change cannot slip through silently).
"""

from __future__ import annotations

import sys
import tempfile
from pathlib import Path

from mapper.errors import MapperError

REPO_ROOT = Path(__file__).resolve().parents[2]
PROTO_ROOT = REPO_ROOT / "proto"
#: The contract's import path under ``PROTO_ROOT`` (its name in reflection).
CONTRACT_PATH = "mapper/v1"
PROTO_DIR = PROTO_ROOT / CONTRACT_PATH
PACKAGE_PATH = "mapper/service/proto_gen"
PACKAGE = PACKAGE_PATH.replace("/", ".")


class CodegenError(MapperError):
    """protoc failed or the contract directory is missing."""


def proto_files(proto_dir: Path = PROTO_DIR) -> list[Path]:
    files = sorted(proto_dir.glob("*.proto"))
    if not files:
        raise CodegenError(f"no .proto files in {proto_dir}")
    return files


def _rewrite(text: str, module: str, name: str) -> str:
    """Point the generated module ``text`` of ``<module>_pb2`` at this package."""
    src_pkg = CONTRACT_PATH.replace("/", ".")
    required = [
        # message classes record the module that defines them (pickling, repr)
        (f"'{src_pkg}.{module}_pb2'", f"'{PACKAGE}.{module}_pb2'"),
    ]
    if name.endswith("_grpc.py"):
        required = [(f"from {src_pkg} import {module}_pb2", f"from {PACKAGE} import {module}_pb2")]
    for old, new in required:
        if old not in text:
            raise CodegenError(f"{name}: expected {old!r} in protoc's output; update codegen.py")
        text = text.replace(old, new)
    # the version-mismatch message names the generated file
    return text.replace(f"{CONTRACT_PATH}/{name}", f"{PACKAGE_PATH}/{name}")


def generate(out_root: Path, proto_dir: Path = PROTO_DIR) -> list[Path]:
    """Run protoc on the contract; write the stubs under ``out_root/mapper/service/proto_gen``.

    Returns the generated files (sorted).
    """
    import grpc_tools
    from grpc_tools import protoc

    out_root = Path(out_root)
    target = out_root / PACKAGE_PATH
    target.mkdir(parents=True, exist_ok=True)
    well_known = Path(grpc_tools.__file__).parent / "_proto"
    root = proto_dir.parent.parent  # proto_dir is <root>/mapper/v1
    protos = proto_files(proto_dir)
    written = []
    with tempfile.TemporaryDirectory(prefix="mapper-codegen-") as tmp:
        argv = [
            "grpc_tools.protoc",
            f"-I{root}",
            f"-I{well_known}",
            f"--python_out={tmp}",
            f"--pyi_out={tmp}",
            f"--grpc_python_out={tmp}",
            *(f"{CONTRACT_PATH}/{p.name}" for p in protos),
        ]
        rc = protoc.main(argv)
        if rc != 0:
            raise CodegenError(f"protoc failed with exit code {rc}: {' '.join(argv)}")
        for p in protos:
            module = p.stem
            for suffix in ("_pb2.py", "_pb2.pyi", "_pb2_grpc.py"):
                name = module + suffix
                src = Path(tmp) / CONTRACT_PATH / name
                if not src.exists():
                    raise CodegenError(f"protoc wrote no {name}")
                text = src.read_text()
                if not name.endswith(".pyi"):
                    text = _rewrite(text, module, name)
                (target / name).write_text(text)
                written.append(target / name)
    return sorted(written)


def main() -> int:
    out = generate(REPO_ROOT)
    init = REPO_ROOT / PACKAGE_PATH / "__init__.py"
    if not init.exists():
        init.write_text('"""Generated gRPC stubs (grpcio-tools); do not edit."""\n')
    for p in out:
        print(p.relative_to(REPO_ROOT))
    return 0


if __name__ == "__main__":
    sys.exit(main())
