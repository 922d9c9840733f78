"""Regenerate the committed gRPC code from protos/ (`python -m trajgen_client._proto.generate`).

The client ships its own copy so that it never imports the server package `trajgen`. Both copies
describe the same file, `trajgen/v1/trajgen.proto`, and protobuf's default pool refuses a second,
different file of one name ("duplicate file name"): an installed client one proto version behind
or ahead of the server would break every process that imports both (the service's own tests do).
So the client's copy is rewritten to build its descriptors in a private pool of its own.
"""

from __future__ import annotations

import sys
import tempfile
from pathlib import Path

PACKAGE_DIR = Path(__file__).resolve().parent
# clients/python/src/trajgen_client/_proto -> repository root / protos (a source checkout only)
PROTO_ROOT = PACKAGE_DIR.parents[4] / "protos"
PROTO = "trajgen/v1/trajgen.proto"
# protoc writes `from trajgen.v1 import ...`; inside this package that module path is:
_IMPORT_FROM = "from trajgen.v1 import"
_IMPORT_TO = "from trajgen_client._proto.trajgen.v1 import"
_POOL_FROM = "DESCRIPTOR = _descriptor_pool.Default().AddSerializedFile("
_POOL_TO = """# trajgen_client: a private pool (see trajgen_client/_proto/generate.py), holding the
# well-known types this file imports.
_POOL = _descriptor_pool.DescriptorPool()
_POOL.AddSerializedFile(google_dot_protobuf_dot_struct__pb2.DESCRIPTOR.serialized_pb)
DESCRIPTOR = _POOL.AddSerializedFile("""


def _rewrite(text: str) -> str:
    """Package-relative imports, and (in trajgen_pb2.py) the private descriptor pool."""
    text = text.replace(_IMPORT_FROM, _IMPORT_TO)
    if _POOL_FROM in text:
        if "google_dot_protobuf_dot_struct__pb2" not in text:  # a new import: add it above
            raise RuntimeError("the proto's imports changed: update _POOL_TO in generate.py")
        text = text.replace(_POOL_FROM, _POOL_TO)
    return text


def generate(out_dir: Path = PACKAGE_DIR, proto_root: Path = PROTO_ROOT) -> list[Path]:
    """Run protoc (grpcio-tools) on the proto and write the Python files under out_dir.

    Returns:
      the files written (`trajgen/v1/trajgen_pb2{.py,.pyi,_grpc.py}`), plus missing `__init__.py`.
    """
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
            target = out_dir / path.relative_to(tmp)
            target.parent.mkdir(parents=True, exist_ok=True)
            target.write_text(_rewrite(path.read_text()))
            written.append(target)
        for package in {t.parent for t in written} | {t.parent.parent for t in written}:
            init = package / "__init__.py"
            if package != out_dir and not init.exists():
                init.write_text("")
    return written


if __name__ == "__main__":
    for written_path in generate():
        print(written_path, file=sys.stderr)
