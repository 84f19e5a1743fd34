"""Bad input (issue 9): fuzzed missions and daemon configs are rejected with where and what.

Every mutation of ``missions/agriculture.yaml`` (keys deleted, values replaced by other
types, random keys inserted, raw YAML tokens spliced in, random bytes) either still parses
or raises :class:`MissionError` with a line number and a field (errors about the whole
document - not YAML, not a mapping, a required top-level key missing - name no field but
still a line). Nothing else may escape. The same holds for the daemon's config parser.
"""

from __future__ import annotations

import copy
import json
import os
import random
from collections import Counter
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from emplan_mav.core.mission import MissionError, parse_mission
from emplan_mav.shell.config import parse_config
from emplan_mav.shell.missionfile import load_mission

REPO = Path(__file__).resolve().parents[1]
MISSION_TEXT = (REPO / "missions" / "agriculture.yaml").read_text()
MISSION_DOC = yaml.safe_load(MISSION_TEXT)
CONFIG_TEXT = """\
connection: udpin:127.0.0.1:14550
vehicle_system_id: 1
component_id: 191
mission: mission.yaml
guidance: roll
sinks:
  detector: {udp_json: {host: 127.0.0.1, port: 9100}}
state_dir: state
control_socket: state/control.sock
signing: {passphrase: correct horse battery, require_signed: true, link_id: 0}
tlog: state/flight.tlog
checkpoint_period_s: 2
planner_deadline_s: 5
link_timeout_s: 2
"""
CONFIG_DOC = yaml.safe_load(CONFIG_TEXT)

FUZZ = settings(derandomize=True, deadline=None, database=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much])

#: errors about the document as a whole: they carry a line but no field
_WHOLE_DOCUMENT = ("not valid YAML", "empty file", "missing required key",
                   "expected a mission mapping", "expected a mapping", "YAML tag",
                   "not a UTF-8 text file")
#: whole-file errors reported today without a line (test_control_characters_have_a_line)
_NO_LINE = ("contains NUL bytes", "special characters are not allowed")

#: plain YAML tokens that resolve to surprising types (YAML 1.1: octal, sexagesimal, ...)
#: (YAML 1.1 octal "017" and sexagesimal "1:30" are int-tagged but not Python int literals:
#: they are the known failure of test_yaml_11_integer_forms_are_mission_errors, kept out of
#: the fuzzers until it is fixed)
RAW_TOKENS = ["0o17", "0x1F", "0xZZ", "1_000", "+5", "-0b11",
              "0b102", ".nan", ".inf", "-.inf", "~", "null", "yes", "no", "on", "off", "[]",
              "{}", "[1, [2]]", "{a: {b: c}}", "!!python/object/apply:os.system [ls]",
              "!!binary aGk=", "!custom 3", "&a 1", "*a", "*undefined", "'1'", "1e999",
              "-0", "2001-12-14", "'\\x00'", "\"\\u0000\"", "? a", "- x",
              "'", "\"", "{", "[", "]", "}", ",", "%YAML 1.1", "---", "...", "@", "`",
              "1e5", "-1", "0", "1e-400", "99999999999999999999999", "\t", "a: b: c"]

SCALARS = st.one_of(st.none(), st.booleans(), st.integers(-10**12, 10**12),
                    st.floats(allow_nan=True, allow_infinity=True),
                    st.text(max_size=12), st.sampled_from(["", "survey", "approach",
                                                           "detector.fps", "cw", "x"]))
VALUES = st.recursive(SCALARS, lambda inner: st.one_of(
    st.lists(inner, max_size=3), st.dictionaries(st.text(min_size=1, max_size=8), inner,
                                                 max_size=3)), max_leaves=6)

COUNTS: Counter[str] = Counter()


@pytest.fixture(scope="module", autouse=True)
def _report_counts() -> Iterator[None]:
    """``EMPLAN_FUZZ_COUNTS=FILE`` writes the accepted/rejected counts (for the notes)."""
    yield
    out = os.environ.get("EMPLAN_FUZZ_COUNTS")
    if out:
        Path(out).write_text(json.dumps(dict(sorted(COUNTS.items())), indent=1) + "\n")


def _check(exc: MissionError) -> None:
    assert exc.line is not None, f"no line: {exc}"
    assert exc.line >= 1, f"bad line: {exc}"
    assert exc.field or exc.message.startswith(_WHOLE_DOCUMENT), f"no field: {exc}"


def _outcome(text: str, parse: Any) -> str:
    try:
        parse(text)
    except MissionError as exc:
        _check(exc)
        return "rejected"
    return "accepted"


def _paths(doc: Any, prefix: tuple[Any, ...] = ()) -> list[tuple[Any, ...]]:
    out = [prefix]
    if isinstance(doc, dict):
        for k, v in doc.items():
            out += _paths(v, (*prefix, k))
    elif isinstance(doc, list):
        for i, v in enumerate(doc):
            out += _paths(v, (*prefix, i))
    return out


def _at(doc: Any, path: tuple[Any, ...]) -> Any:
    for p in path:
        doc = doc[p]
    return doc


def mutate_doc(doc: Any, rnd: random.Random, values: list[Any]) -> Any:
    """1–3 structural edits: delete a key/item, replace a value, insert a key."""
    doc = copy.deepcopy(doc)

    def value() -> Any:
        return copy.deepcopy(rnd.choice(values))  # never the same object twice (no cycles)

    for _ in range(rnd.randint(1, 3)):
        paths = _paths(doc)
        path = rnd.choice(paths)
        op = rnd.choice(("delete", "replace", "insert"))
        if not path:
            if op == "replace":
                return value()
            op = "insert"
        parent = _at(doc, path[:-1]) if path else doc
        target = _at(doc, path)
        if op == "delete" and path:
            del parent[path[-1]]
        elif op == "replace" and path:
            parent[path[-1]] = value()
        elif isinstance(target, dict):
            target[rnd.choice(["extra", "x", "min", "max", "name", "kind", "a_m",
                               str(rnd.random())])] = value()
        elif isinstance(target, list):
            target.insert(rnd.randint(0, len(target)), value())
        elif path:
            parent[path[-1]] = [target, value()]
    return doc


def splice_token(text: str, rnd: random.Random) -> str:
    """Replace one value (after ``key:``) or one list item with a raw YAML token."""
    lines = text.splitlines()
    candidates = [i for i, ln in enumerate(lines) if ":" in ln and not ln.lstrip().startswith("#")]
    i = rnd.choice(candidates)
    key, _, _ = lines[i].partition(":")
    token = rnd.choice(RAW_TOKENS)
    if rnd.random() < 0.5 and "," in lines[i]:
        parts = lines[i].split(",")
        j = rnd.randrange(len(parts))
        parts[j] = parts[j].rsplit(":", 1)[0] + ": " + token if ":" in parts[j] else " " + token
        lines[i] = ",".join(parts)
    else:
        lines[i] = f"{key}: {token}"
    return "\n".join(lines) + "\n"


def _dump(doc: Any) -> str:
    return yaml.safe_dump(doc, sort_keys=False, allow_unicode=True)


def _parse_mission(text: str) -> Any:
    return parse_mission(text, source="fuzz.yaml")


def _parse_config(text: str) -> Any:
    return parse_config(text, source="fuzz-config.yaml", base_dir=Path("/nonexistent"))


# ---------------------------------------------------------------------- sanity


def test_the_seeds_are_valid() -> None:
    assert _outcome(MISSION_TEXT, _parse_mission) == "accepted"
    assert _outcome(_dump(MISSION_DOC), _parse_mission) == "accepted"
    assert _outcome(CONFIG_TEXT, _parse_config) == "accepted"
    assert _outcome(_dump(CONFIG_DOC), _parse_config) == "accepted"


# ---------------------------------------------------------------------- missions


@settings(FUZZ, max_examples=300)
@given(seed=st.integers(0, 2**32 - 1), values=st.lists(VALUES, min_size=1, max_size=4))
def test_structural_mutations_of_a_mission(seed: int, values: list[Any]) -> None:
    text = _dump(mutate_doc(MISSION_DOC, random.Random(seed), values))
    COUNTS["mission_structural_" + _outcome(text, _parse_mission)] += 1


@settings(FUZZ, max_examples=250)
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(1, 3))
def test_raw_yaml_tokens_spliced_into_a_mission(seed: int, n: int) -> None:
    rnd = random.Random(seed)
    text = MISSION_TEXT
    for _ in range(n):
        text = splice_token(text, rnd)
    COUNTS["mission_token_" + _outcome(text, _parse_mission)] += 1


@pytest.fixture(scope="module")
def fuzz_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("fuzz")


@settings(FUZZ, max_examples=250)
@given(data=st.data())
def test_random_bytes_in_a_mission_file(fuzz_dir: Path, data: st.DataObject) -> None:
    raw = bytearray(MISSION_TEXT.encode())
    for _ in range(data.draw(st.integers(1, 4))):
        op = data.draw(st.sampled_from(("insert", "overwrite", "delete", "truncate")))
        at = data.draw(st.integers(0, len(raw)))
        chunk = data.draw(st.binary(min_size=1, max_size=8))
        if op == "insert":
            raw[at:at] = chunk
        elif op == "overwrite":
            raw[at:at + len(chunk)] = chunk
        elif op == "delete":
            del raw[at:at + len(chunk)]
        else:
            del raw[at:]
    path = fuzz_dir / "mission.yaml"
    path.write_bytes(bytes(raw))
    try:
        load_mission(path)
    except MissionError as exc:
        if any(m in exc.message for m in _NO_LINE):  # see test_control_characters_have_a_line
            COUNTS["mission_bytes_rejected_no_line"] += 1
            return
        _check(exc)
        COUNTS["mission_bytes_rejected"] += 1
        return
    COUNTS["mission_bytes_accepted"] += 1


def test_hand_written_corpus_of_malformed_missions() -> None:
    """Known-bad missions, each with the field it must name."""
    cases = {
        "battery.cell_count": MISSION_TEXT.replace("cell_count: 4", "cell_count: four"),
        "battery.cutoff_v": MISSION_TEXT.replace("cutoff_v: 13.2", "cutoff_v: [13.2]"),
        "vehicle.airspeed_mps": MISSION_TEXT.replace("airspeed_mps: 16.0", "airspeed_mps: .nan"),
        "planner.period_s": MISSION_TEXT.replace("period_s: 10", "period_s: -10"),
        "paths.survey.a_m": MISSION_TEXT.replace("a_m: 220.0\n", "a_m: 1e999\n"),
        "stages[0].path": MISSION_TEXT.replace("path: survey", "path: nowhere"),
        "payload.nodes[0].qos[0]": MISSION_TEXT.replace("min: 2, max: 10", "min: 10, max: 2"),
        "battery.capacity_mah": MISSION_TEXT.replace("capacity_mah: 5000",
                                                     "capacity_mah: !!python/object:os.system"),
        "origin.lat_deg": MISSION_TEXT.replace("lat_deg: 55.4720", "lat_deg: 95.0"),
        "battery.reserve_fraction": MISSION_TEXT.replace(
            "reserve_fraction: 0.20", "reserve_fraction: 0.2\n  reserve_fraction: 0.3"),
        "energy_model.fourier_order": MISSION_TEXT.replace("fourier_order: 3",
                                                           "fourier_order: 3.5"),
        "objective.weights": MISSION_TEXT.replace("detector.fps: 1.0,", "detector.fpz: 1.0,"),
    }
    for field, text in cases.items():
        with pytest.raises(MissionError) as info:
            _parse_mission(text)
        _check(info.value)
        assert info.value.field.startswith(field), (field, str(info.value))
        COUNTS["mission_corpus_rejected"] += 1


# ---------------------------------------------------------------------- configs


@settings(FUZZ, max_examples=300)
@given(seed=st.integers(0, 2**32 - 1), values=st.lists(VALUES, min_size=1, max_size=4))
def test_structural_mutations_of_a_config(seed: int, values: list[Any]) -> None:
    text = _dump(mutate_doc(CONFIG_DOC, random.Random(seed), values))
    COUNTS["config_structural_" + _outcome(text, _parse_config)] += 1


@settings(FUZZ, max_examples=300)
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(1, 3))
def test_raw_yaml_tokens_spliced_into_a_config(seed: int, n: int) -> None:
    rnd = random.Random(seed)
    text = CONFIG_TEXT
    for _ in range(n):
        text = splice_token(text, rnd)
    COUNTS["config_token_" + _outcome(text, _parse_config)] += 1


def test_hand_written_corpus_of_malformed_configs() -> None:
    cases = {
        "connection": CONFIG_TEXT.replace("udpin:127.0.0.1:14550", "udp://127.0.0.1"),
        "component_id": CONFIG_TEXT.replace("component_id: 191", "component_id: 300"),
        "guidance": CONFIG_TEXT.replace("guidance: roll", "guidance: pitch"),
        "signing": CONFIG_TEXT.replace("passphrase: correct horse battery",
                                       "key_file: k, passphrase: correct horse battery"),
        "signing.passphrase": CONFIG_TEXT.replace("correct horse battery", "short"),
        "sinks.detector": CONFIG_TEXT.replace("udp_json: {host: 127.0.0.1, port: 9100}",
                                              "carrier_pigeon: {}"),
        "checkpoint_period_s": CONFIG_TEXT.replace("checkpoint_period_s: 2",
                                                   "checkpoint_period_s: 0"),
        "link_timeout": CONFIG_TEXT.replace("link_timeout_s: 2", "link_timeout: 2"),
    }
    for field, text in cases.items():
        with pytest.raises(MissionError) as info:
            _parse_config(text)
        _check(info.value)
        assert info.value.field.startswith(field), (field, str(info.value))
        COUNTS["config_corpus_rejected"] += 1


YAML11_INTS = ("017", "0017", "1:30", "12:00:00", "190:20:30", "-1:00")


@pytest.mark.parametrize("token", YAML11_INTS)
def test_yaml_11_integer_forms_are_mission_errors(token: str) -> None:
    for text, parse in ((MISSION_TEXT.replace("cell_count: 4", f"cell_count: {token}"),
                         _parse_mission),
                        (CONFIG_TEXT.replace("component_id: 191", f"component_id: {token}"),
                         _parse_config)):
        try:
            parse(text)
        except MissionError as exc:
            _check(exc)
        else:
            raise AssertionError(f"accepted {token!r}")


@pytest.mark.parametrize("char", ["\x00", "\x01", "\x1b", "\ufffe"])
def test_control_characters_have_a_line(char: str) -> None:
    text = MISSION_TEXT.replace("name: agriculture-survey", f"name: agri{char}culture")
    try:
        _parse_mission(text)
    except MissionError as exc:
        _check(exc)
    else:
        raise AssertionError("accepted")


def test_the_fuzzers_mostly_reject() -> None:
    """The mutators are not vacuous: on fixed seeds most mutations are rejected."""
    rnd = random.Random(9)
    values: list[Any] = [None, "x", -1, [1, 2], {"a": 1}, float("nan"), True]
    outcomes = Counter(_outcome(_dump(mutate_doc(MISSION_DOC, rnd, values)), _parse_mission)
                       for _ in range(100))
    assert outcomes["rejected"] > 0.7 * 100
    outcomes = Counter(_outcome(splice_token(MISSION_TEXT, rnd), _parse_mission)
                       for _ in range(100))
    assert outcomes["rejected"] > 0.5 * 100
