"""Generate the Python stubs of the gRPC contract with grpcio-tools.

The contract lives in ``proto/mapper/v1/``; the generated modules are committed under
``mapper/service/proto_gen/`` and never edited by hand. Regenerate after changing a
``.proto``::

    python -m mapper.service.codegen

``tests/test_service_codegen.py`` regenerates into a temporary directory and fails when the
committed stubs are stale.

protoc writes Python imports from the file's import path, so the contract directory is mapped
onto the virtual path ``mapper/service/proto_gen`` (``-I<virtual>=<dir>``): the generated
``mapper_pb2_grpc.py`` then imports ``mapper.service.proto_gen.mapper_pb2``, a real module of
this package.
"""

from __future__ import annotations

import sys
from pathlib import Path

from mapper.errors import MapperError

REPO_ROOT = Path(__file__).resolve().parents[2]
PROTO_DIR = REPO_ROOT / "proto" / "mapper" / "v1"
PACKAGE_PATH = "mapper/service/proto_gen"


class CodegenError(MapperError):
    """protoc failed or the contract directory is missing."""


def proto_files(proto_dir: Path = PROTO_DIR) -> list[Path]:
    files = sorted(proto_dir.glob("*.proto"))
    if not files:
        raise CodegenError(f"no .proto files in {proto_dir}")
    return files


def generate(out_root: Path, proto_dir: Path = PROTO_DIR) -> list[Path]:
    """Run protoc on the contract; write the stubs under ``out_root/mapper/service/proto_gen``.

    Returns the generated files (sorted).
    """
    import grpc_tools
    from grpc_tools import protoc

    out_root = Path(out_root)
    out_root.mkdir(parents=True, exist_ok=True)
    well_known = Path(grpc_tools.__file__).parent / "_proto"
    files = [f"{PACKAGE_PATH}/{p.name}" for p in proto_files(proto_dir)]
    argv = [
        "grpc_tools.protoc",
        f"-I{PACKAGE_PATH}={proto_dir}",
        f"-I{well_known}",
        f"--python_out={out_root}",
        f"--pyi_out={out_root}",
        f"--grpc_python_out={out_root}",
        *files,
    ]
    rc = protoc.main(argv)
    if rc != 0:
        raise CodegenError(f"protoc failed with exit code {rc}: {' '.join(argv)}")
    return sorted(p for p in (out_root / PACKAGE_PATH).glob("*_pb2*.py*"))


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
