"""Regenerate the committed gRPC code from protos/ (`python -m trajgen.transports.proto.generate`)."""

from __future__ import annotations

import sys
import tempfile
from pathlib import Path

PACKAGE_DIR = Path(__file__).resolve().parent
PROTO_ROOT = PACKAGE_DIR.parents[3] / "protos"  # repository root / protos
PROTO = "trajgen/v1/trajgen.proto"
# protoc writes `from trajgen.v1 import ...`; inside this package that module path is:
_IMPORT_FROM = "from trajgen.v1 import"
_IMPORT_TO = "from trajgen.transports.proto.trajgen.v1 import"


def generate(out_dir: Path = PACKAGE_DIR, proto_root: Path = PROTO_ROOT) -> list[Path]:
    """Run protoc (grpcio-tools) on the proto and write the Python files under out_dir."""
    import grpc_tools
    from grpc_tools import protoc

    well_known = Path(grpc_tools.__file__).parent / "_proto"
    written = []
    with tempfile.TemporaryDirectory() as tmp:
        status = protoc.main(["protoc", f"-I{proto_root}", f"-I{well_known}", f"--python_out={tmp}",
                              f"--pyi_out={tmp}", f"--grpc_python_out={tmp}",
                              str(proto_root / PROTO)])
        if status != 0:
            raise RuntimeError(f"protoc failed with status {status}")
        for path in sorted(Path(tmp).rglob("*.py*")):
            rel = path.relative_to(tmp)
            target = out_dir / rel
            target.parent.mkdir(parents=True, exist_ok=True)
            target.write_text(path.read_text().replace(_IMPORT_FROM, _IMPORT_TO))
            written.append(target)
        for package in {t.parent for t in written} | {t.parent.parent for t in written}:
            init = package / "__init__.py"
            if package != out_dir and not init.exists():
                init.write_text("")
    return written


if __name__ == "__main__":
    for path in generate():
        print(path, file=sys.stderr)
