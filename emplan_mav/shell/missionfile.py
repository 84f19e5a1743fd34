"""Reading mission files from disk (the core's parser never touches files)."""

from __future__ import annotations

import json
from pathlib import Path

import yaml

from emplan_mav.core.mission import Mission, MissionError, parse_mission
from emplan_mav.core.mission.parse import MAX_MISSION_BYTES, compose_mission


def read_mission_text(path: Path) -> str:
    """Read a mission file as UTF-8 text, or raise :class:`MissionError` saying why not."""
    source = str(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise MissionError(f"cannot read: {exc.strerror or exc}", source=source) from None
    if len(data) > MAX_MISSION_BYTES:
        raise MissionError(f"file is larger than {MAX_MISSION_BYTES} bytes", source=source)
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as exc:
        line = data.count(b"\n", 0, exc.start) + 1
        column = exc.start - (data.rfind(b"\n", 0, exc.start) + 1) + 1
        raise MissionError(f"not a UTF-8 text file (invalid byte {data[exc.start]:#04x})",
                           source=source, line=line, column=column) from None


def load_mission(path: str | Path) -> Mission:
    """Load and validate a mission file; CSV tables are resolved next to the file."""
    p = Path(path)
    base = p.parent

    def read_text(rel: str) -> str:
        target = (base / rel)
        data = target.read_bytes()
        if len(data) > MAX_MISSION_BYTES:
            raise OSError(f"{rel} is larger than {MAX_MISSION_BYTES} bytes")
        return data.decode("utf-8", errors="replace")

    return parse_mission(read_mission_text(p), source=str(path), read_text=read_text)


def parse_uploaded(text: str, *, source: str, base_dir: Path | None = None) -> Mission:
    """Validate a mission received over the control socket (CSV tables only from ``base_dir``)."""
    if base_dir is None:
        return parse_mission(text, source=source)
    root = base_dir.resolve()

    def read_text(rel: str) -> str:
        target = (root / rel).resolve()
        if root not in target.parents:
            raise OSError(f"{rel} is outside {root}")
        return target.read_text(encoding="utf-8", errors="replace")

    return parse_mission(text, source=source, read_text=read_text)


def inline_tables(text: str, mission: Mission) -> str:
    """``text`` with a ``power_table.powprofiler_csv`` reference replaced by the table inline
    (``axes`` and ``power_w``, from ``mission``, the same text loaded beside its file).

    An upload is parsed by the daemon far from the uploader's files; inlined, the mission
    is whole in the text the daemon keeps. The rest of the text, comments included, is
    unchanged; text without a CSV reference is returned as it is."""
    root = compose_mission(text, mission.source)
    payload = root.get("payload")
    table = None if payload is None else payload.get("power_table")
    if table is None or not isinstance(table.node, yaml.MappingNode):
        return text
    found = [(k, v) for k, v in table.node.value
             if isinstance(k, yaml.ScalarNode) and k.value == "powprofiler_csv"]
    if not found:
        return text
    knode, vnode = found[0]
    spec = mission.payload.power_table
    axes = [list(a) for a in spec.axes]
    values = spec.values_array().tolist()
    if table.node.flow_style:
        new = f"axes: {json.dumps(axes)}, power_w: {json.dumps(values)}"
    else:
        indent = " " * knode.start_mark.column
        new = (f"axes: {json.dumps(axes)}  # inlined from {vnode.value} by emplan-mav upload"
               f"\n{indent}power_w: {json.dumps(values)}")
    out = text[:knode.start_mark.index] + new + text[vnode.end_mark.index:]
    inlined = parse_mission(out, source=mission.source)  # no file access: whole, or fails
    if inlined.payload.power_table != spec:
        raise MissionError("the power table inlined for the upload differs from the CSV",
                           source=mission.source)
    return out
