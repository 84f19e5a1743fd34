"""Strict YAML: text → a tree of :class:`Node`, every error at its file, line, column and
field.

The YAML is composed into a node tree with PyYAML's *safe* loader and never constructed
into Python objects by PyYAML: only the plain scalar, sequence and mapping tags are
accepted, so ``!!python/object`` and friends are rejected with their position, and anchors
and aliases are refused. Every value is read through :class:`Node`, which remembers its
line, column and field path; its typed accessors raise :class:`MissionError` naming the
file, line, column and field and what was expected. Unknown keys are errors, with a "did
you mean" for a likely typo (:meth:`Node.done`, :meth:`Node.fail_on_typo`).

Used by the mission parser (``core/mission/parse.py``) and the daemon's configuration
(``shell/config.py``) alike.
"""

from __future__ import annotations

import difflib
import math
from collections.abc import Iterator
from typing import NoReturn

import yaml

from emplan_mav.core.errors import MissionError

#: the largest file composed (bytes)
MAX_BYTES = 1 << 20

_STR = "tag:yaml.org,2002:str"
_INT = "tag:yaml.org,2002:int"
_FLOAT = "tag:yaml.org,2002:float"
_BOOL = "tag:yaml.org,2002:bool"
_NULL = "tag:yaml.org,2002:null"
_MAP = "tag:yaml.org,2002:map"
_SEQ = "tag:yaml.org,2002:seq"
_ALLOWED_TAGS = {_STR, _INT, _FLOAT, _BOOL, _NULL, _MAP, _SEQ}

class Node:
    """A YAML node with its field path; typed accessors raise :class:`MissionError`."""

    def __init__(self, node: yaml.Node, path: str, source: str) -> None:
        self.node = node
        self.path = path
        self.source = source
        self._used: set[str] = set()
        #: every key looked for (read or not): the valid keys an unknown one is matched to
        self._asked: set[str] = set()

    # -- errors -------------------------------------------------------------------------
    def fail(self, message: str) -> NoReturn:
        mark = self.node.start_mark
        raise MissionError(message, source=self.source, line=mark.line + 1,
                           column=mark.column + 1, field=self.path)

    # -- scalars --------------------------------------------------------------------------
    def _scalar(self) -> tuple[str, str]:
        if not isinstance(self.node, yaml.ScalarNode):
            self.fail(f"expected a single value, got a {kind(self.node)}")
        return self.node.tag, self.node.value

    def is_null(self) -> bool:
        return isinstance(self.node, yaml.ScalarNode) and self.node.tag == _NULL

    def str_(self) -> str:
        tag, value = self._scalar()
        if tag != _STR:
            self.fail(f"expected a string, got {value!r}")
        return value

    def bool_(self) -> bool:
        tag, value = self._scalar()
        if tag != _BOOL:
            self.fail(f"expected true or false, got {value!r}")
        return value.lower() in ("true", "yes", "on")

    def float_(self, *, min: float | None = None, max: float | None = None,
               min_open: bool = False) -> float:
        tag, value = self._scalar()
        if tag not in (_INT, _FLOAT):
            self.fail(f"expected a number, got {value!r}")
        try:
            x = float(yaml.safe_load(value)) if tag == _FLOAT else float(int(value, 0))
        except (ValueError, TypeError):
            self.fail(f"expected a number, got {value!r}")
        if not math.isfinite(x):
            self.fail(f"expected a finite number, got {value!r}")
        if min is not None and (x < min or (min_open and x <= min)):
            self.fail(f"expected a number {'>' if min_open else '>='} {min:g}, got {x:g}")
        if max is not None and x > max:
            self.fail(f"expected a number <= {max:g}, got {x:g}")
        return x

    def pos(self) -> float:
        return self.float_(min=0.0, min_open=True)

    def int_(self, *, min: int | None = None, max: int | None = None) -> int:
        tag, value = self._scalar()
        if tag != _INT:
            self.fail(f"expected a whole number, got {value!r}")
        digits = value.lstrip("+-")
        if len(digits) > 1 and digits.isdigit() and digits.startswith("0"):
            self.fail(f"a whole number with a leading zero is ambiguous (YAML 1.1 reads it "
                      f"as octal), got {value!r}")
        try:
            x = int(value.replace("_", ""), 10 if digits.isdigit() else 0)
        except ValueError:  # YAML 1.1 sexagesimal (1:30) and friends
            self.fail(f"expected a whole number in decimal, got {value!r}")
        if min is not None and x < min:
            self.fail(f"expected a whole number >= {min}, got {x}")
        if max is not None and x > max:
            self.fail(f"expected a whole number <= {max}, got {x}")
        return x

    def choice(self, options: tuple[str, ...]) -> str:
        value = self.str_()
        if value not in options:
            self.fail(f"expected one of {', '.join(options)}, got {value!r}")
        return value

    # -- sequences ------------------------------------------------------------------------
    def seq(self, *, nonempty: bool = False) -> list[Node]:
        if not isinstance(self.node, yaml.SequenceNode):
            self.fail(f"expected a list, got a {kind(self.node)}")
        items = [Node(n, f"{self.path}[{i}]", self.source) for i, n in enumerate(self.node.value)]
        if nonempty and not items:
            self.fail("expected a non-empty list")
        return items

    def floats(self, *, nonempty: bool = True) -> tuple[float, ...]:
        return tuple(n.float_() for n in self.seq(nonempty=nonempty))

    # -- mappings -------------------------------------------------------------------------
    def _pairs(self) -> list[tuple[str, yaml.Node, yaml.Node]]:
        if not isinstance(self.node, yaml.MappingNode):
            self.fail(f"expected a mapping of keys to values, got a {kind(self.node)}")
        out: list[tuple[str, yaml.Node, yaml.Node]] = []
        seen: set[str] = set()
        for k, v in self.node.value:
            if not (isinstance(k, yaml.ScalarNode) and k.tag == _STR):
                Node(k, self.path, self.source).fail("expected a string key")
            if k.value in seen:
                Node(k, self._child_path(k.value), self.source).fail("duplicate key")
            seen.add(k.value)
            out.append((k.value, k, v))
        return out

    def keys(self) -> list[str]:
        return [k for k, _, _ in self._pairs()]

    def has(self, key: str) -> bool:
        self._asked.add(key)
        return key in self.keys()

    def _child_path(self, key: str) -> str:
        return f"{self.path}.{key}" if self.path else key

    def get(self, key: str) -> Node | None:
        self._asked.add(key)
        for k, _, v in self._pairs():
            if k == key:
                self._used.add(key)
                return Node(v, self._child_path(key), self.source)
        return None

    def req(self, key: str) -> Node:
        child = self.get(key)
        if child is None:
            # a typo is more helpful pointed at where it is than reported as a missing key
            self.fail_on_typo(key)
            self.fail(f"missing required key {key!r}")
        return child

    def fail_on_typo(self, *keys: str) -> None:
        """Fail at an unread key that looks like a misspelling of one of ``keys``."""
        for k, knode, _ in self._pairs():
            if k in self._used or k in keys:
                continue
            close = difflib.get_close_matches(k, keys, 1, 0.75)
            if close:
                Node(knode, self._child_path(k), self.source).fail(
                    f"unknown key {k!r} (did you mean {close[0]!r}?)")

    def items(self) -> Iterator[tuple[str, Node]]:
        for k, _, v in self._pairs():
            self._used.add(k)
            yield k, Node(v, self._child_path(k), self.source)

    def done(self, allowed: tuple[str, ...] = ()) -> None:
        """Fail on the first key that was neither read nor listed in ``allowed``.

        The message lists every valid key (each one the parser looked for, read or absent)
        and names the closest as "did you mean" when the unknown key looks like a typo."""
        valid = self._asked | self._used | set(allowed)
        for k, knode, _ in self._pairs():
            if k not in self._used and k not in allowed:
                close = difflib.get_close_matches(k, sorted(valid - {k}), 1, 0.75)
                hint = f"did you mean {close[0]!r}? " if close else ""
                Node(knode, self._child_path(k), self.source).fail(
                    f"unknown key {k!r} ({hint}expected one of: {', '.join(sorted(valid))})")


def kind(node: yaml.Node) -> str:
    if isinstance(node, yaml.MappingNode):
        return "mapping"
    if isinstance(node, yaml.SequenceNode):
        return "list"
    return f"value {node.value!r}" if isinstance(node, yaml.ScalarNode) else "node"


def check_tags(node: yaml.Node, source: str) -> None:
    """Reject every non-plain tag (``!!python/object``, custom ``!tags``) before anything else."""
    stack: list[tuple[yaml.Node, str]] = [(node, "")]
    seen: set[int] = set()
    while stack:
        n, path = stack.pop()
        if id(n) in seen:
            # an alias: PyYAML shares the anchored node; refusing a second visit keeps the
            # walk linear (an "alias bomb" would otherwise expand exponentially)
            m = n.start_mark
            raise MissionError("YAML anchors and aliases (&name, *name) are not allowed",
                               source=source, line=m.line + 1, column=m.column + 1, field=path)
        seen.add(id(n))
        if n.tag not in _ALLOWED_TAGS:
            m = n.start_mark
            raise MissionError(f"YAML tag {n.tag!r} is not allowed (only plain values, lists "
                               "and mappings)", source=source, line=m.line + 1,
                               column=m.column + 1, field=path)
        if isinstance(n, yaml.SequenceNode):
            stack.extend((v, f"{path}[{i}]") for i, v in enumerate(n.value))
        elif isinstance(n, yaml.MappingNode):
            for k, v in n.value:
                key = k.value if isinstance(k, yaml.ScalarNode) else "?"
                child = f"{path}.{key}" if path else str(key)
                stack.extend(((k, child), (v, child)))


def line_column(text: str, offset: int) -> tuple[int, int]:
    """1-based line and column of character ``offset`` in ``text``."""
    line = text.count("\n", 0, offset) + 1
    return line, offset - (text.rfind("\n", 0, offset) + 1) + 1


def compose(text: str, source: str, *, expected: str = "a mapping") -> Node:
    """Compose ``text`` safely into a root :class:`Node` (no object construction): a
    mapping, else an error that says ``expected`` (what the file should hold)."""
    if len(text.encode("utf-8", errors="replace")) > MAX_BYTES:
        raise MissionError(f"file is larger than {MAX_BYTES} bytes", source=source)
    if "\x00" in text:
        line, column = line_column(text, text.index("\x00"))
        raise MissionError("not valid YAML: NUL bytes are not allowed", source=source,
                           line=line, column=column)
    try:
        root = yaml.compose(text, Loader=yaml.SafeLoader)
    except yaml.reader.ReaderError as exc:
        line, column = line_column(text, exc.position)
        char = exc.character if isinstance(exc.character, str) else chr(exc.character)
        raise MissionError(f"not valid YAML: control character {char!r} is not allowed",
                           source=source, line=line, column=column) from None
    except yaml.MarkedYAMLError as exc:
        mark = exc.problem_mark or exc.context_mark
        detail = str(exc.problem or exc.context)
        if exc.context and exc.context_mark is not None and exc.problem_mark is not None:
            detail += f" ({exc.context} at line {exc.context_mark.line + 1})"
        raise MissionError(f"not valid YAML: {detail}", source=source,
                           line=None if mark is None else mark.line + 1,
                           column=None if mark is None else mark.column + 1) from None
    except yaml.YAMLError as exc:
        raise MissionError(f"not valid YAML: {exc}", source=source) from None
    if root is None:
        raise MissionError(f"empty file: expected {expected}",
                           source=source, line=1, column=1)
    check_tags(root, source)
    node = Node(root, "", source)
    if not isinstance(root, yaml.MappingNode):
        node.fail(f"expected {expected}, got a {kind(root)}")
    return node
