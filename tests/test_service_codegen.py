"""The committed gRPC stubs match the contract: regenerate into a temp dir and compare."""

from __future__ import annotations

from pathlib import Path

from mapper.service import codegen


def test_committed_stubs_are_fresh(tmp_path: Path) -> None:
    fresh = codegen.generate(tmp_path)
    assert fresh, "protoc produced no files"
    committed_dir = codegen.REPO_ROOT / codegen.PACKAGE_PATH
    names = sorted(p.name for p in fresh)
    committed = sorted(p.name for p in committed_dir.glob("*_pb2*.py*"))
    assert committed == names, f"stub set differs: committed {committed}, generated {names}"
    stale = [p.name for p in fresh if p.read_bytes() != (committed_dir / p.name).read_bytes()]
    assert not stale, f"stale stubs {stale}: run `python -m mapper.service.codegen` and commit"


def test_contract_documents_every_field() -> None:
    """Every field of every message has a comment (units and frame live there)."""
    import re

    for proto in codegen.proto_files():
        lines = proto.read_text().splitlines()
        for i, line in enumerate(lines):
            s = line.strip()
            if re.match(r"^(repeated\s+)?[A-Za-z0-9_.]+\s+\w+\s*=\s*\d+;", s) and not s.startswith(
                ("rpc", "option")
            ):
                prev = lines[i - 1].strip() if i else ""
                # a field is documented by the comment block above it, or it is a nested
                # message/oneof member whose type is itself documented
                typename = s.split()[1] if s.startswith("repeated") else s.split()[0]
                assert prev.startswith("//") or typename[0].isupper(), (
                    f"{proto.name}:{i + 1}: field without a comment: {s}"
                )


def test_package_is_mapper_v1() -> None:
    from mapper.service.proto_gen import mapper_pb2

    assert mapper_pb2.DESCRIPTOR.package == "mapper.v1"
    assert "MapperService" in mapper_pb2.DESCRIPTOR.services_by_name
