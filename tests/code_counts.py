"""Public functions per package: how many are fully annotated and how many have a docstring.

    python tests/code_counts.py [ROOT]        # ROOT: a checkout (default: this one)
    python tests/code_counts.py --list [ROOT] # also print the undocumented qualified names

A public function is a ``def`` at module level or in a public class whose name does not start
with ``_`` (dunders excluded), in a module whose path has no ``_``-prefixed part; fully annotated:
every parameter but ``self``/``cls`` and the return. Classes are counted for docstrings. Tests,
examples and vendored files are not packages and are skipped. Used for the issue's before/after
figures; not a test.
"""

from __future__ import annotations

import ast
import sys
from pathlib import Path

PACKAGES = ("core", "drivers", "server")


def _annotated(fn: ast.FunctionDef | ast.AsyncFunctionDef, method: bool) -> bool:
    a = fn.args
    params = [*a.posonlyargs, *a.args, *a.kwonlyargs]
    if method and params and params[0].arg in ("self", "cls"):
        params = params[1:]
    extra = [p for p in (a.vararg, a.kwarg) if p is not None]
    return fn.returns is not None and all(p.annotation is not None for p in [*params, *extra])


def _public(name: str) -> bool:
    return not name.startswith("_")


def count_module(tree: ast.Module, undocumented: list[str] | None = None, prefix: str = "") -> dict[str, int]:
    """Counts for one module; appends ``prefix``-qualified names lacking a docstring to ``undocumented``."""
    c = {"functions": 0, "annotated": 0, "documented": 0, "classes": 0, "classes_documented": 0}
    missing = undocumented if undocumented is not None else []

    def doc(node: ast.FunctionDef | ast.AsyncFunctionDef | ast.ClassDef, key: str, qual: str) -> None:
        if ast.get_docstring(node) is not None:
            c[key] += 1
        else:
            missing.append(f"{prefix}{qual}")

    def visit_fn(fn: ast.FunctionDef | ast.AsyncFunctionDef, method: bool, qual: str) -> None:
        if not _public(fn.name):
            return
        c["functions"] += 1
        c["annotated"] += _annotated(fn, method)
        doc(fn, "documented", qual)

    for node in tree.body:
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            visit_fn(node, method=False, qual=node.name)
        elif isinstance(node, ast.ClassDef) and _public(node.name):
            c["classes"] += 1
            doc(node, "classes_documented", node.name)
            for item in node.body:
                if isinstance(item, (ast.FunctionDef, ast.AsyncFunctionDef)):
                    visit_fn(item, method=True, qual=f"{node.name}.{item.name}")
    return c


def count_package(folder: Path, undocumented: list[str] | None = None) -> dict[str, int]:
    total = {"modules": 0, "functions": 0, "annotated": 0, "documented": 0, "classes": 0, "classes_documented": 0}
    for path in sorted(folder.rglob("*.py")):
        rel = path.relative_to(folder)
        if any(part.startswith("_") and part != "__init__.py" for part in rel.parts) or "vendor" in rel.parts:
            continue
        total["modules"] += 1
        module = ".".join((folder.name, *path.relative_to(folder).with_suffix("").parts)) + ":"
        tree = ast.parse(path.read_text(encoding="utf-8"))
        for k, v in count_module(tree, undocumented, module).items():
            total[k] += v
    return total


def main(argv: list[str]) -> int:
    listing = "--list" in argv
    argv = [a for a in argv if a != "--list"]
    root = Path(argv[0]) if argv else Path(__file__).resolve().parent.parent
    undocumented: list[str] = []
    print(f"{'package':8} {'modules':>7} {'public fns':>10} {'annotated':>14} {'documented':>14} {'classes doc':>14}")
    for pkg in PACKAGES:
        t = count_package(root / pkg, undocumented)
        n = max(t["functions"], 1)
        print(
            f"{pkg:8} {t['modules']:7d} {t['functions']:10d} "
            f"{t['annotated']:6d} ({100 * t['annotated'] / n:3.0f} %) "
            f"{t['documented']:6d} ({100 * t['documented'] / n:3.0f} %) "
            f"{t['classes_documented']:4d}/{t['classes']:<4d} "
        )
    if listing:
        print(*undocumented, sep="\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
