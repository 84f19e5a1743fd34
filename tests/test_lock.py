"""The lock (constraints.txt) against what is installed and what pyproject.toml declares.

The README's two commands install with ``pip install -c constraints.txt``; these tests fail
when the lock no longer covers what the extras pull in (a new dependency, or a dependency's
new dependency), when the environment the tests run in is not the locked one, or when
pyproject.toml's ranges no longer admit the lock.
"""

from __future__ import annotations

import tomllib
from importlib import metadata
from pathlib import Path

import pytest
from conftest import REPO
from packaging.markers import default_environment
from packaging.requirements import Requirement
from packaging.utils import canonicalize_name
from packaging.version import Version

LOCK = REPO / "constraints.txt"
PROJECT = "emplan-mav"
#: the extras a user installs through the README (test; sim and plot) and the ones the test
#: extra already contains (serial, dask): the lock covers them all
EXTRAS = ("test", "plot", "sim", "serial", "dask")


def _lock(path: Path = LOCK) -> dict[str, Version]:
    pins: dict[str, Version] = {}
    for n, raw in enumerate(path.read_text().splitlines(), 1):
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        name, sep, version = line.partition("==")
        assert sep, f"constraints.txt:{n}: not an exact pin: {line!r}"
        assert version, f"constraints.txt:{n}: not an exact pin: {line!r}"
        key = canonicalize_name(name)
        assert key not in pins, f"constraints.txt:{n}: {name} pinned twice"
        pins[key] = Version(version)
    return pins


def _declared() -> list[Requirement]:
    project = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]
    reqs = [Requirement(r) for r in project["dependencies"]]
    for extra in EXTRAS:
        reqs += [Requirement(r) for r in project["optional-dependencies"][extra]]
    return reqs


def _closure(roots: list[Requirement]) -> dict[str, set[str]]:
    """Every distribution the roots pull in, as installed here: name -> who asked for it."""
    env = default_environment()
    wanted: dict[str, set[str]] = {}
    todo = [(r, PROJECT) for r in roots]
    seen: set[tuple[str, frozenset[str]]] = set()
    while todo:
        req, parent = todo.pop()
        key = canonicalize_name(req.name)
        wanted.setdefault(key, set()).add(parent)
        if (key, frozenset(req.extras)) in seen:
            continue
        seen.add((key, frozenset(req.extras)))
        try:
            dist = metadata.distribution(req.name)
        except metadata.PackageNotFoundError:
            continue  # reported by the test as not installed
        for text in dist.requires or []:
            sub = Requirement(text)
            extras = req.extras or {""}
            if sub.marker is None or any(sub.marker.evaluate({**env, "extra": e})
                                         for e in extras):
                todo.append((sub, key))
    return wanted


def test_lock_pins_every_installed_dependency_at_its_installed_version() -> None:
    pins = _lock()
    wanted = _closure(_declared())
    missing = {k: sorted(v) for k, v in wanted.items() if k not in pins}
    assert not missing, (f"constraints.txt lacks {missing} (package: who needs it); "
                         "refresh it with .ci/refresh-lock (docs/dependencies.md)")
    off = {}
    for key in wanted:
        try:
            have = Version(metadata.version(key))
        except metadata.PackageNotFoundError:
            off[key] = ("not installed", str(pins[key]))
            continue
        if have != pins[key]:
            off[key] = (str(have), str(pins[key]))
    assert not off, (f"installed versions differ from the lock (installed, locked): {off}; "
                     "install with `pip install -c constraints.txt '.[test]'` as the README "
                     "says")


def test_declared_ranges_admit_the_lock_and_have_upper_bounds() -> None:
    pins = _lock()
    for req in _declared():
        key = canonicalize_name(req.name)
        assert key in pins, f"{req} is declared but not locked"
        assert req.specifier.contains(pins[key], prereleases=True), (
            f"pyproject.toml's {req} does not admit the lock's {pins[key]}")
        assert any(s.operator == "<" for s in req.specifier), (
            f"pyproject.toml's {req} has no upper bound below an untested major version")
        assert any(s.operator == ">=" for s in req.specifier), (
            f"pyproject.toml's {req} has no tested lower bound")


def test_readme_commands_install_from_the_lock() -> None:
    readme = (REPO / "README.md").read_text()
    for marker in ("<!-- main-command -->", "<!-- test-command -->"):
        block = readme.split(marker, 1)[1].split("```sh", 1)[1].split("```", 1)[0]
        assert "pip install -c constraints.txt " in block, f"{marker} does not use the lock"


@pytest.mark.parametrize("bad", ["numpy>=2\n", "numpy==2.4.6\nnumpy==2.4.6\n"])
def test_a_lock_line_that_is_not_one_exact_pin_is_refused(bad: str, tmp_path: Path) -> None:
    path = tmp_path / "constraints.txt"
    path.write_text(bad)
    with pytest.raises(AssertionError, match=r"constraints\.txt:"):
        _lock(path)
