"""Regenerate drivers/abb/egm_pb2.py from drivers/abb/egm.proto with protoc (grpcio-tools).

The generated module is kept in the tree so that an install needs no compiler; the test suite
(tests/drivers/test_egm_proto.py) regenerates it and fails if the checked-in copy differs, so the
two cannot drift apart. Run: ``python -m drivers.abb.gen_egm [--check]``.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent
PROTO = HERE / "egm.proto"
GENERATED = HERE / "egm_pb2.py"


def generate(out_dir: Path) -> Path:
    """Run protoc on egm.proto into out_dir; returns the generated egm_pb2.py path."""
    from grpc_tools import protoc  # test/dev dependency only

    rc = protoc.main(["protoc", f"-I{HERE}", f"--python_out={out_dir}", str(PROTO)])
    if rc != 0:
        raise RuntimeError(f"protoc failed on {PROTO} (exit {rc})")
    return Path(out_dir) / "egm_pb2.py"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m drivers.abb.gen_egm", description=__doc__.splitlines()[0])
    p.add_argument("--check", action="store_true", help="only compare; exit 1 if egm_pb2.py is out of date")
    a = p.parse_args(argv)
    with tempfile.TemporaryDirectory() as d:
        fresh = generate(Path(d)).read_bytes()
    if a.check:
        same = GENERATED.exists() and GENERATED.read_bytes() == fresh
        print("egm_pb2.py is up to date" if same else "egm_pb2.py is out of date: run python -m drivers.abb.gen_egm")
        return 0 if same else 1
    GENERATED.write_bytes(fresh)
    print(f"wrote {GENERATED}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
