"""Maps the card's top-level folders under one import namespace: core/ -> vertip.core, ...

Kept in setup.py (not a static list in pyproject.toml) so a new sub-package is picked up
without editing packaging metadata.
"""

from pathlib import Path

from setuptools import setup

ROOT = Path(__file__).parent
FOLDERS = ("core", "server", "drivers", "web", "recordings")


def _packages() -> tuple[list[str], dict[str, str]]:
    packages, package_dir = [], {}
    for folder in FOLDERS:
        name = f"vertip.{folder}"
        packages.append(name)
        package_dir[name] = folder
        for init in sorted((ROOT / folder).rglob("__init__.py")):
            rel = init.parent.relative_to(ROOT / folder)
            if rel.parts and "__pycache__" not in rel.parts:
                packages.append(".".join((name, *rel.parts)))
    return packages, package_dir


packages, package_dir = _packages()
setup(
    packages=packages,
    package_dir=package_dir,
    package_data={
        "vertip.web": ["*.html", "*.js", "*.css", "vendor/*", "static/*", "static/**/*"],
        "vertip.recordings": ["*.jsonl", "*.md"],
        "vertip.drivers": ["*.toml", "*.json", "*.md", "sim/calibrations/*.json", "py.typed"],
        "vertip.core": ["py.typed"],  # PEP 561: the packages ship their annotations
        "vertip.server": ["py.typed"],
    },
    include_package_data=True,
)
