"""Regenerate ``protocol/tloc_pb2.py`` from ``protocol/tloc.proto``.

Run from anywhere, as a script (it must not import the ``protocol`` package,
whose ``tloc_pb2`` may be the stale file being replaced)::

    .venv/bin/pip install --no-deps grpcio-tools==1.65.5
    .venv/bin/python protocol/generate.py

``--no-deps`` because grpcio-tools 1.65.5 declares ``protobuf<6`` but is
used here only for its bundled protoc; the project's protobuf runtime stays.

Why exactly grpcio-tools 1.65.5: its protoc (protobuf 5.26.1) is the newest
whose Python output does not call ``runtime_version.ValidateProtobufRuntimeVersion``.
Later protoc versions stamp their own version as the minimum runtime (and
runtime 5.26 has no ``runtime_version`` module at all), which would break
the project's ``protobuf>=5.26`` range. The 1.65.5 output was checked to
import and round-trip under protobuf 5.26.1, 5.29.5, 6.33.0 and 7.37.0.

The test extra installs grpcio-tools 1.86.0 instead (protoc 35.1; it requires
protobuf >= 7.35.1, < 8, so it leaves the current runtime in place): the drift
test only compiles the descriptor, which both protoc versions produce alike.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from importlib import metadata
from pathlib import Path

GRPCIO_TOOLS_VERSION = "1.65.5"
REPO_ROOT = Path(__file__).resolve().parent.parent
PROTO_FILE = Path("protocol") / "tloc.proto"  # relative to REPO_ROOT: names the file in descriptors


def _protoc(*options: str) -> None:
    """Run grpcio-tools' bundled protoc on tloc.proto with the given output options."""
    from grpc_tools import protoc  # dev-time dependency only; imported lazily

    args = ["protoc", f"--proto_path={REPO_ROOT}", *options, str(REPO_ROOT / PROTO_FILE)]
    if protoc.main(args) != 0:
        raise RuntimeError(f"protoc failed: {' '.join(args)}")


def compile_file_descriptor() -> bytes:
    """Compile tloc.proto and return its serialized FileDescriptorProto.

    Used by the tests to check the committed tloc_pb2.py against the .proto.
    ``json_name`` is dropped, as protoc's Python generator drops it from the
    descriptor it embeds, so the two compare equal when nothing else differs.
    """
    from google.protobuf.descriptor_pb2 import FileDescriptorSet

    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "tloc.desc"
        _protoc(f"--descriptor_set_out={out}")
        (file,) = FileDescriptorSet.FromString(out.read_bytes()).file
    messages = list(file.message_type)
    while messages:
        message = messages.pop()
        messages.extend(message.nested_type)
        for field in message.field:
            field.ClearField("json_name")
    return file.SerializeToString()


def generate() -> Path:
    """Write protocol/tloc_pb2.py next to tloc.proto; return its path."""
    _protoc(f"--python_out={REPO_ROOT}")
    return REPO_ROOT / PROTO_FILE.with_name("tloc_pb2.py")


def main(argv: list[str] | None = None) -> int:
    """Command-line entry: refuse other grpcio-tools versions unless --any-version."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--any-version",
        action="store_true",
        help=f"allow a grpcio-tools other than {GRPCIO_TOOLS_VERSION} (output may need a newer protobuf)",
    )
    args = parser.parse_args(argv)
    try:
        installed = metadata.version("grpcio-tools")
    except metadata.PackageNotFoundError:
        print(f"grpcio-tools is not installed: pip install --no-deps grpcio-tools=={GRPCIO_TOOLS_VERSION}")
        return 1
    if installed != GRPCIO_TOOLS_VERSION and not args.any_version:
        print(f"grpcio-tools {installed} found, {GRPCIO_TOOLS_VERSION} expected (see this file's docstring)")
        return 1
    print(f"wrote {generate()} with grpcio-tools {installed}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
