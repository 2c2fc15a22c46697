"""Package layering, read from every module's imports (ast): no service imports another.

What two services share lives in ``common/`` or in a shared package beside it
(``tracking/``); those packages import no service.
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SHARED = ("common", "tracking")


def imported_modules(path: Path, root: Path) -> list[tuple[int, str]]:
    """(line, absolute module name) of each import in ``path``; relative imports resolved."""
    package = path.relative_to(root).parts[:-1]
    out = []
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            out += [(node.lineno, alias.name) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = package[: len(package) - node.level + 1] if node.level else ()
            module = ".".join([*base, *([node.module] if node.module else [])])
            if node.module is None or module == "services":  # the names are packages
                out += [(node.lineno, f"{module}.{alias.name}") for alias in node.names]
            else:
                out.append((node.lineno, module))
    return out


def _service(module: str) -> str | None:
    parts = module.split(".")
    return parts[1] if parts[0] == "services" and len(parts) > 1 else None


def crossings(root: Path) -> list[str]:
    """Imports of ``services/<a>/`` modules from ``services/<b>/``, and of any service
    from a shared package, as ``path:line imports module``."""
    found = []
    for path in sorted(root.glob("services/*/**/*.py")):
        own = path.relative_to(root / "services").parts[0]
        found += [
            f"{path.relative_to(root)}:{line} imports {module}"
            for line, module in imported_modules(path, root)
            if _service(module) not in (None, own)
        ]
    for package in SHARED:
        for path in sorted((root / package).rglob("*.py")):
            found += [
                f"{path.relative_to(root)}:{line} imports {module}"
                for line, module in imported_modules(path, root)
                if module.split(".")[0] == "services"
            ]
    return found


def test_checker_finds_absolute_relative_and_nested_imports(tmp_path):
    files = {
        "services/a/x.py": "import services.b.y\n",
        "services/a/sub/z.py": "def f():\n    from ...b import y\n",
        "services/a/ok.py": "from services.a import x\nfrom . import ok\nimport common.g1\n",
        "services/b/y.py": "from services import a\n",
        "common/c.py": "from services.b.y import thing\n",
        "tracking/t.py": "import numpy\n",
    }
    for name, text in files.items():
        (tmp_path / name).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / name).write_text(text)
    assert crossings(tmp_path) == [
        "services/a/sub/z.py:2 imports services.b",
        "services/a/x.py:1 imports services.b.y",
        "services/b/y.py:1 imports services.a",
        "common/c.py:1 imports services.b.y",
    ]


def test_no_service_imports_another_service():
    found = crossings(ROOT)
    assert not found, "shared code belongs in common/ or tracking/:\n" + "\n".join(found)
