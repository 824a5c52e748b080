"""Type-check the package the way it is imported: `vertip.core`, `vertip.drivers`, `vertip.server`.

setup.py maps the top-level folders under the `vertip` namespace, and the editable install
resolves that with an import hook mypy cannot see; so this links the folders into a temporary
`vertip/` tree and runs mypy there with the settings in pyproject.toml ([tool.mypy]).
Exit status is mypy's.
"""

from __future__ import annotations

import os
import re
import sys
import tempfile
from pathlib import Path

from mypy import api

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("core", "drivers", "server")


def main(argv: list[str]) -> int:
    with tempfile.TemporaryDirectory(prefix="vertip-mypy-") as tmp:
        ns = Path(tmp) / "vertip"
        ns.mkdir()
        for folder in PACKAGES:
            os.symlink(ROOT / folder, ns / folder)
        os.environ["MYPYPATH"] = tmp
        targets = [a for p in PACKAGES for a in ("-p", f"vertip.{p}")]
        cache = ROOT / ".mypy_cache"
        stdout, stderr, status = api.run(
            ["--config-file", str(ROOT / "pyproject.toml"), "--cache-dir", str(cache), *targets, *argv],
        )
        # Report paths relative to the checkout, not the temporary link tree.
        sys.stdout.write(re.sub(r"\S*vertip-mypy-[^/]+/vertip/", "", stdout))
        sys.stderr.write(stderr)
        return status


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
