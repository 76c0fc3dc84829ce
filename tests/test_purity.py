"""app/positioning stays pure: numpy, OpenCV and the standard library only."""

from __future__ import annotations

import ast
import sys
from pathlib import Path

ALLOWED = {"numpy", "cv2", "app", "__future__"}
ROOT = Path(__file__).resolve().parents[1] / "app" / "positioning"


def _imports(path: Path) -> set[str]:
    names: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            names |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module.split(".")[0])
            if node.module.startswith("app.") and not node.module.startswith("app.positioning"):
                names.add(node.module)
    return names


def test_positioning_imports_only_numpy_opencv_and_stdlib() -> None:
    bad = {}
    for path in ROOT.rglob("*.py"):
        extra = {
            n for n in _imports(path)
            if n not in ALLOWED and n not in sys.stdlib_module_names
        }
        if extra:
            bad[str(path.relative_to(ROOT))] = sorted(extra)
    assert bad == {}
