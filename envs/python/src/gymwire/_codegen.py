"""Regenerates the stubs in ``gymwire/v1`` from ``proto/gymwire/v1`` with grpcio-tools.

Run ``python -m gymwire._codegen`` from the repository after changing the schema; a test
regenerates into a temporary folder and fails if the committed stubs differ.
"""

from __future__ import annotations

import pathlib
import sys

PROTOS = ("tensor", "space", "env", "rollout", "service", "robot")
SERVICES = ("service", "robot")


def repo_root() -> pathlib.Path:
    """The repository root (the folder holding ``proto/``)."""
    return pathlib.Path(__file__).resolve().parents[4]


def generate(out_dir: pathlib.Path, proto_root: pathlib.Path | None = None) -> list[pathlib.Path]:
    """Generates ``*_pb2.py``, ``*_pb2.pyi`` and ``service_pb2_grpc.py`` under ``out_dir/gymwire/v1``.

    Args:
        out_dir: where the ``gymwire/v1`` package tree is written.
        proto_root: the folder holding ``gymwire/v1/*.proto``; defaults to ``<repo>/proto``.

    Returns:
        The generated files.

    Raises:
        RuntimeError: protoc failed; its message says why.
    """
    import importlib.resources

    from grpc_tools import protoc  # imported here: only needed to regenerate

    root = proto_root or repo_root() / "proto"
    well_known = str(importlib.resources.files("grpc_tools") / "_proto")
    files = [str(root / "gymwire" / "v1" / f"{p}.proto") for p in PROTOS]
    args = ["protoc", f"-I{root}", f"-I{well_known}", f"--python_out={out_dir}", f"--pyi_out={out_dir}",
            f"--grpc_python_out={out_dir}", *files]
    if protoc.main(args) != 0:
        raise RuntimeError(f"protoc failed on {files}")
    v1 = out_dir / "gymwire" / "v1"
    # Only service.proto and robot.proto define services; the other *_pb2_grpc.py files are
    # empty shells.
    for p in PROTOS:
        if p not in SERVICES:
            (v1 / f"{p}_pb2_grpc.py").unlink(missing_ok=True)
    return sorted(v1.glob("*_pb2*"))


if __name__ == "__main__":
    written = generate(pathlib.Path(__file__).resolve().parents[1])
    print("\n".join(str(p) for p in written))
    sys.exit(0)
