"""Lint, types and the architecture rule, as part of the suite."""

from __future__ import annotations

import ast
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]

#: what the pure core may never import
FORBIDDEN_IN_CORE = ("asyncio", "socket", "time", "pymavlink", "emplan_mav.shell",
                     "selectors", "threading", "subprocess", "emplan_sim")


def _imports(path: Path) -> set[str]:
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    out: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            out.add(node.module)
    return out


@pytest.mark.parametrize("path", sorted((REPO / "emplan_mav" / "core").rglob("*.py")),
                         ids=lambda p: str(p.relative_to(REPO)))
def test_core_is_pure(path: Path) -> None:
    bad = {m for m in _imports(path)
           if any(m == f or m.startswith(f + ".") for f in FORBIDDEN_IN_CORE)}
    assert not bad, f"{path} imports {sorted(bad)}; the core must stay free of I/O and clocks"


def test_no_print_in_library_code() -> None:
    offenders = []
    for path in sorted((REPO / "emplan_mav").rglob("*.py")) + sorted((REPO / "sim").rglob("*.py")):
        tree = ast.parse(path.read_text(encoding="utf-8"))
        for node in ast.walk(tree):
            if (isinstance(node, ast.Call) and isinstance(node.func, ast.Name)
                    and node.func.id == "print"):
                offenders.append(f"{path}:{node.lineno}")
    assert not offenders, offenders


def test_every_package_is_installed() -> None:
    """Every folder with an __init__.py is listed in pyproject's package list."""
    import tomllib

    listed = set(tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"][
        "packages"])
    found = {".".join(p.parent.relative_to(REPO).parts)
             for p in (REPO / "emplan_mav").rglob("__init__.py")}
    found |= {"emplan_sim" + "".join("." + x for x in p.parent.relative_to(REPO / "sim").parts)
              for p in (REPO / "sim").rglob("__init__.py")}
    assert found <= listed, f"not in pyproject packages: {sorted(found - listed)}"


def _tool(name: str) -> str:
    exe = Path(sys.executable).parent / name
    if exe.exists():
        return str(exe)
    found = shutil.which(name)
    if found is None:
        pytest.fail(f"{name} is not installed (it is in the test extra)")
    return found


def test_ruff_clean() -> None:
    r = subprocess.run([_tool("ruff"), "check", "emplan_mav", "sim", "tests"], cwd=REPO,
                       capture_output=True, text=True, timeout=300, check=False)
    assert r.returncode == 0, r.stdout + r.stderr


def test_mypy_strict_clean() -> None:
    r = subprocess.run([_tool("mypy"), "--strict", "emplan_mav"], cwd=REPO,
                       capture_output=True, text=True, timeout=600, check=False)
    assert r.returncode == 0, r.stdout + r.stderr
