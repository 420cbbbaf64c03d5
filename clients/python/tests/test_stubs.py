"""The committed gRPC stubs are what generate.py makes from proto/ today."""

import filecmp
import importlib.util
import subprocess
import sys
from pathlib import Path

import pytest

PKG = Path(__file__).resolve().parents[1]
COMMITTED = PKG / "uspc_client" / "_proto"


def test_stubs_are_fresh(tmp_path):
    if importlib.util.find_spec("grpc_tools") is None:
        pytest.fail("grpcio-tools is not installed: pip install 'uspc-client[dev]' (grpcio-tools==1.85.1)")
    out = tmp_path / "_proto"
    proc = subprocess.run(
        [sys.executable, str(PKG / "generate.py"), "--out", str(out)], capture_output=True, text=True
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    fresh = sorted(p.relative_to(out) for p in out.rglob("*") if p.is_file() and "__pycache__" not in p.parts)
    committed = sorted(
        p.relative_to(COMMITTED) for p in COMMITTED.rglob("*") if p.is_file() and "__pycache__" not in p.parts
    )
    assert fresh == committed, f"generated files differ: {fresh} vs committed {committed}"
    stale = [str(p) for p in fresh if not filecmp.cmp(out / p, COMMITTED / p, shallow=False)]
    assert not stale, (
        f"stale stubs {stale}: run `python clients/python/generate.py` and commit uspc_client/_proto/"
    )


def test_stubs_import_as_package():
    from uspc_client._proto.uspc.v1 import uspc_pb2, uspc_pb2_grpc

    assert uspc_pb2.DESCRIPTOR.name == "uspc/v1/uspc.proto"
    assert hasattr(uspc_pb2_grpc, "UspcStub")
