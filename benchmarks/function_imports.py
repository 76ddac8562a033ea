"""Import statements inside functions, per module of a package (docs/architecture.md says
which belong there: optional extras, and torch kept out of `lssm --help`).

Run: python benchmarks/function_imports.py [PACKAGE_DIR] [-v]
"""

from __future__ import annotations

import argparse
import ast
from collections import Counter
from pathlib import Path


def function_imports(path: Path) -> list[tuple[int, str]]:
    """(line, imported module) of every import statement inside a function of ``path``."""
    found = []
    for fn in ast.walk(ast.parse(path.read_text())):
        if isinstance(fn, (ast.FunctionDef, ast.AsyncFunctionDef)):
            for node in ast.walk(fn):
                if isinstance(node, ast.Import):
                    found.append((node.lineno, ", ".join(a.name for a in node.names)))
                elif isinstance(node, ast.ImportFrom):
                    found.append((node.lineno, "." * node.level + (node.module or "")))
    return found


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("package", nargs="?", default=str(Path(__file__).resolve().parents[1] / "lssm_cli"))
    ap.add_argument("-v", "--verbose", action="store_true", help="list every import")
    args = ap.parse_args()
    root = Path(args.package)
    counts: Counter[str] = Counter()
    for path in sorted(root.rglob("*.py")):
        name = str(path.relative_to(root.parent))
        for line, module in sorted(function_imports(path)):
            counts[name] += 1
            if args.verbose:
                print(f"{name}:{line}: {module}")
    print(f"{sum(counts.values())} imports inside functions")
    for name, n in counts.most_common():
        print(f"{n:>4}  {name}")


if __name__ == "__main__":
    main()
