"""The packages ship their annotations (PEP 561): a build of the project puts ``py.typed`` in
``vertip.core``, ``vertip.drivers`` and ``vertip.server`` (``vertip`` itself is a namespace, so
each package carries its own marker)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
TYPED = ("core", "drivers", "server")


def test_a_build_ships_py_typed_in_every_typed_package(tmp_path: Path) -> None:
    build = tmp_path / "lib"
    subprocess.run(
        [sys.executable, "setup.py", "-q", "build_py", "--build-lib", str(build)],
        cwd=ROOT,
        check=True,
        capture_output=True,
        timeout=120,
    )
    assert sorted(p.parent.name for p in (build / "vertip").glob("*/py.typed")) == sorted(TYPED)
