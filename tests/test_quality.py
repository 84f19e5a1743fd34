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
                     "emplan_mav.lab", "selectors", "threading", "subprocess", "emplan_sim")


def _imports(path: Path) -> set[str]:
    """Every module `path` imports: ``import``, ``from ... import`` (relative ones resolved
    against the file's place under the repository) and ``importlib.import_module("...")``
    with a literal name. Top-level and function-level imports alike."""
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    here = list(path.relative_to(REPO).parent.parts)
    out: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = here[:len(here) - node.level + 1] if node.level else []
            module = ".".join([*base, *([node.module] if node.module else [])])
            out.add(module)
            out.update(f"{module}.{a.name}" for a in node.names)  # a name may be a module
        elif (isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute)
              and node.func.attr == "import_module" and node.args
              and isinstance(node.args[0], ast.Constant) and isinstance(node.args[0].value, str)):
            out.add(node.args[0].value)
    return out


def _under(module: str, packages: tuple[str, ...]) -> bool:
    return any(module == p or module.startswith(p + ".") for p in packages)


@pytest.mark.parametrize("path", sorted((REPO / "emplan_mav" / "core").rglob("*.py")),
                         ids=lambda p: str(p.relative_to(REPO)))
def test_core_is_pure(path: Path) -> None:
    bad = {m for m in _imports(path) if _under(m, FORBIDDEN_IN_CORE)}
    assert not bad, f"{path} imports {sorted(bad)}; the core must stay free of I/O and clocks"


@pytest.mark.parametrize("path", sorted((REPO / "emplan_mav" / "shell").rglob("*.py")),
                         ids=lambda p: str(p.relative_to(REPO)))
def test_the_daemon_never_imports_the_lab(path: Path) -> None:
    """The daemon's modules (`emplan_mav/shell/`) import nothing of the offline lab
    (`emplan_mav/lab/`: sim, campaign, runreport, replay); the lab may use the daemon's."""
    bad = {m for m in _imports(path) if _under(m, ("emplan_mav.lab",))}
    assert not bad, f"{path} imports {sorted(bad)}; the daemon must not depend on the lab"


@pytest.mark.parametrize("path", sorted((REPO / "sim").rglob("*.py")),
                         ids=lambda p: str(p.relative_to(REPO)))
def test_the_sitl_depends_on_the_core_at_most(path: Path) -> None:
    """`sim/` (installed as `emplan_sim`, whatever that name) imports neither the daemon's
    shell nor the lab: the files are parsed, the package name is not trusted."""
    bad = {m for m in _imports(path) if _under(m, ("emplan_mav.shell", "emplan_mav.lab"))
           or (_under(m, ("emplan_mav",)) and m != "emplan_mav"
               and not _under(m, ("emplan_mav.core",)))}
    assert not bad, f"{path} imports {sorted(bad)}; the SITL may import emplan_mav.core only"


@pytest.mark.parametrize("path", sorted((REPO / "emplan_mav" / "core" / "mission").rglob("*.py")),
                         ids=lambda p: str(p.relative_to(REPO)))
def test_the_mission_model_does_not_import_the_planner(path: Path) -> None:
    """`core/mission/` (the model, its parser and derived figures) imports nothing of
    `core/planner/`: shared maths lives in a neutral module (`core/maths.py`)."""
    bad = {m for m in _imports(path) if _under(m, ("emplan_mav.core.planner",))}
    assert not bad, f"{path} imports {sorted(bad)}; the mission must not depend on the planner"


@pytest.mark.parametrize("path", sorted((REPO / "emplan_mav" / "shell").rglob("*.py")),
                         ids=lambda p: str(p.relative_to(REPO)))
def test_the_daemon_imports_no_private_name_of_the_core(path: Path) -> None:
    """The daemon's modules use the core's public names only (`shell/config.py` read the
    mission parser's `_Node` until the strict-YAML reader was made a module of its own)."""
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    bad = sorted(f"{node.module}.{a.name}" for node in ast.walk(tree)
                 if isinstance(node, ast.ImportFrom) and node.module
                 and _under(node.module, ("emplan_mav.core",))
                 for a in node.names if a.name.startswith("_"))
    assert not bad, f"{path} imports {bad}; use the core's public names"


#: issue #27's sizes: no core module over this many lines, and the engine's class under
#: ``ENGINE_CLASS_LINES`` (it keeps intake, stages, swap, status and checkpoint)
CORE_MODULE_LINES = 700
ENGINE_CLASS_LINES = 500


def test_core_modules_and_the_engine_stay_within_their_sizes() -> None:
    core = sorted((REPO / "emplan_mav" / "core").rglob("*.py"))
    long = {str(p.relative_to(REPO)): n for p in core
            if (n := len(p.read_text(encoding="utf-8").splitlines())) > CORE_MODULE_LINES}
    assert not long, f"core modules over {CORE_MODULE_LINES} lines: {long}"
    path = REPO / "emplan_mav" / "core" / "engine.py"
    tree = ast.parse(path.read_text(encoding="utf-8"))
    engine = next(n for n in tree.body if isinstance(n, ast.ClassDef) and n.name == "MissionEngine")
    assert engine.end_lineno is not None
    lines = engine.end_lineno - engine.lineno + 1
    assert lines < ENGINE_CLASS_LINES, f"MissionEngine is {lines} lines"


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


def test_the_daemon_reads_wall_clocks_only_through_the_clocks_it_is_given() -> None:
    """`Daemon` takes its wall clocks as arguments (`monotonic`, `perf_counter`,
    `unix_time`); daemon.py calls none of `time.monotonic/perf_counter/time` itself (a
    default argument names the function, it does not call it)."""
    path = REPO / "emplan_mav" / "shell" / "daemon.py"
    tree = ast.parse(path.read_text(encoding="utf-8"))
    calls = [f"{path.name}:{node.lineno} time.{node.func.attr}()" for node in ast.walk(tree)
             if isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute)
             and isinstance(node.func.value, ast.Name) and node.func.value.id == "time"
             and node.func.attr in ("monotonic", "perf_counter", "time", "monotonic_ns",
                                    "perf_counter_ns", "time_ns")]
    assert not calls, calls


def test_policies_are_one_table_and_no_policy_name_is_compared_elsewhere() -> None:
    """core/policies.py has one row per policy name, keyed by it; outside it, no module of
    emplan_mav compares anything with a policy's name (``policy == "greedy"``,
    ``policy in ("mpc", "greedy")``): what a policy does is a field of its row."""
    from emplan_mav.core.policies import POLICIES, POLICY_RULES

    assert tuple(POLICY_RULES) == POLICIES
    assert all(rule.name == name for name, rule in POLICY_RULES.items())
    names = set(POLICIES)
    offenders = []
    for path in sorted((REPO / "emplan_mav").rglob("*.py")):
        if path.name == "policies.py":
            continue
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if not isinstance(node, ast.Compare):
                continue
            for side in (node.left, *node.comparators):
                consts = side.elts if isinstance(side, (ast.Tuple, ast.List, ast.Set)) else [side]
                if any(isinstance(c, ast.Constant) and c.value in names for c in consts):
                    offenders.append(f"{path.relative_to(REPO)}:{node.lineno}")
    assert not offenders, offenders
