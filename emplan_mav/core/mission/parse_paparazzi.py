"""The mission's ``paparazzi:`` section (issue 28): the flight-plan block of each stage, the
autopilot setting of each tunable, and the waypoint that is each ellipse's centre, read with
the same strict errors (file, line, field) as the rest of
:mod:`emplan_mav.core.mission.parse`.

On a Paparazzi fixed-wing the guiding vector field flies on board
(``gvf_ellipse_wp(WP, a, b, alpha)`` in a flight-plan block); the daemon writes the
ellipse's settings over MAVLink (PARAM_SET) and switches blocks (SCRIPT_ITEM). What cannot
be written that way is refused here, with the reason (docs/paparazzi.md, "Which parameters
cannot be written over MAVLink, and why"):

* the centre: a flight-plan waypoint, and a fixed-wing build compiles out the waypoint
  writes (MISSION_ITEM*, ``#ifndef AP``);
* alpha (``gvf_ell_par_alp``): the module's lookup stops at the earlier ``gvf_ell_par_a``,
  a prefix of it, and finds nothing, so the PARAM_SET is dropped unanswered;
* a name of 16 characters: never found (MAVLink's ``param_id`` has no NUL at 16);
* a tunable with no setting (altitude, a circle's radius), and a stage with no block.

Example::

    paparazzi:
      blocks:                     # every stage: the flight-plan block it flies
        survey: {name: survey, index: 3}
        landing: {name: land, index: 5}
      settings:                   # optional: these two are the defaults (the GVF modules)
        survey.a_m: gvf_ell_par_a
        survey.b_m: gvf_ell_par_b
      centres:                    # every ellipse or circle flown: its flight plan waypoint
        survey: SURVEY
"""

from __future__ import annotations

from emplan_mav.core.mission.model import (
    PaparazziBlock,
    PaparazziSpec,
    PathKind,
    PathSpec,
    StageSpec,
)
from emplan_mav.core.strict_yaml import Node

#: MAVLink's param_id field: a name of this length is never found by Paparazzi's lookup
PARAM_ID_LEN = 16

#: the settings the GVF modules (``gvf_module.xml``, ``gvf_classic.xml``) list before
#: alpha, as parameter names, in their order (docs/paparazzi.md row "The ellipse")
GVF_ELLIPSE_NAMES: tuple[str, ...] = (
    "gvf_con_s", "gvf_ell_par_ke", "gvf_ell_par_kn", "gvf_ell_par_a", "gvf_ell_par_b",
    "gvf_ell_par_alp")

#: the default setting of each ellipse tunable (the classic GVF module's)
DEFAULT_SETTINGS: dict[str, str] = {"a_m": "gvf_ell_par_a", "b_m": "gvf_ell_par_b"}

#: mission fields that are fixed on board, and why (what ``settings`` refuses to map)
NOT_WRITABLE: dict[str, str] = {
    "centre": ("the ellipse's centre is the flight plan's waypoint (paparazzi.centres): "
               "a fixed-wing build compiles out MISSION_ITEM/MISSION_ITEM_INT (#ifndef AP), "
               "so MAVLink cannot move it"),
    "rotation_deg": ("it is the ellipse's alpha (gvf_ell_par_alp), and the module's "
                     "lookup stops at the earlier gvf_ell_par_a, a prefix of it, finds "
                     "nothing and drops the PARAM_SET unanswered; the flight plan (or the "
                     "GCS) sets alpha, in radians"),
}


def blocked_by(name: str, earlier: tuple[str, ...]) -> str | None:
    """Why Paparazzi's lookup (``settings_idx_from_param_id``) never finds ``name`` when
    ``earlier`` are the names listed before it, or None: a name of 16 characters or more,
    an earlier name that is a proper prefix of it (docs/paparazzi.md row "The lookup")."""
    if len(name) >= PARAM_ID_LEN:
        return (f"a parameter name of {len(name)} characters is never found by the "
                "module's lookup (MAVLink's 16-byte param_id holds no NUL there)")
    for e in earlier:
        if e != name and name.startswith(e):
            return (f"the module's lookup stops at the earlier setting {e!r}, a prefix of "
                    f"{name!r}, and finds nothing: the PARAM_SET is dropped unanswered")
    return None


def _setting_name(n: Node) -> str:
    text = n.str_()
    if not text or not text.isascii() or not text.isprintable() or " " in text:
        n.fail(f"expected a parameter name of printable ASCII, got {text!r}")
    earlier: tuple[str, ...] = ()
    if text in GVF_ELLIPSE_NAMES:
        earlier = GVF_ELLIPSE_NAMES[:GVF_ELLIPSE_NAMES.index(text)]
    why = blocked_by(text, earlier)
    if why is not None:
        n.fail(f"{text!r} cannot be written over MAVLink: {why}")
    return text


def _block(n: Node) -> PaparazziBlock:
    name_node, index_node = n.get("name"), n.get("index")
    if name_node is None and index_node is None:
        n.fail_on_typo("name", "index")
        n.fail("expected the stage's flight-plan block: 'name', 'index' or both")
    name = None if name_node is None else name_node.str_()
    if name is not None and not 1 <= len(name) <= 49:
        assert name_node is not None
        name_node.fail("expected a block name of 1 to 49 characters (SCRIPT_ITEM's name)")
    # SCRIPT_ITEM's seq goes to the block (uint8_t) seq, clamped to the last block
    index = None if index_node is None else index_node.int_(min=0, max=254)
    n.done()
    return PaparazziBlock(name=name, index=index)


def paparazzi_section(n: Node, paths: dict[str, PathSpec],
                      stages: tuple[StageSpec, ...]) -> PaparazziSpec:
    """``paparazzi: {blocks, settings?, centres}``; see the module docstring."""
    stage_names = [s.name for s in stages]
    blocks: dict[str, PaparazziBlock] = {}
    blocks_node = n.req("blocks")
    for key, bn in blocks_node.items():
        if key not in stage_names:
            bn.fail(f"unknown stage {key!r} (expected one of: {', '.join(stage_names)})")
        blocks[key] = _block(bn)
    for st in stages:
        if st.name not in blocks:
            blocks_node.fail(f"stage {st.name!r} has no flight-plan block: the daemon "
                             "switches blocks by SCRIPT_ITEM and flies only inside the "
                             "mission's blocks")

    tunables = {f"{p.name}.{t.name}": (p, t.name) for p in paths.values() for t in p.tunables}
    settings: dict[str, str] = {}
    for dotted, (p, param) in tunables.items():
        if p.kind is PathKind.ELLIPSE and param in DEFAULT_SETTINGS:
            settings[dotted] = DEFAULT_SETTINGS[param]
    sn = n.get("settings")
    if sn is not None:
        for key, vn in sn.items():
            owner, _, param = key.partition(".")
            if owner in paths and param in NOT_WRITABLE:
                vn.fail(f"{key} cannot be written over MAVLink: {NOT_WRITABLE[param]}")
            if key not in tunables:
                vn.fail(f"unknown tunable {key!r} (expected one of: "
                        f"{', '.join(tunables) or 'none: the mission has no tunable'})")
            settings[key] = _setting_name(vn)
    for dotted in tunables:
        if dotted not in settings:
            (sn or n).fail(f"tunable {dotted} has no autopilot setting: give its parameter "
                           "name in paparazzi.settings (the flight plan's block must read "
                           "that setting), or remove the tunable")
    seen: dict[str, str] = {}
    for dotted, name in settings.items():
        if name in seen:
            (sn or n).fail(f"{dotted} and {seen[name]} are both written to {name!r}")
        seen[name] = dotted

    centres: dict[str, str] = {}
    cn = n.req("centres")
    flown = {st.path for st in stages}
    for key, wn in cn.items():
        cp = paths.get(key)
        if cp is None or cp.kind is PathKind.LINE:
            wn.fail(f"expected an ellipse or circle path, got {key!r} (expected one of: "
                    + ", ".join(q.name for q in paths.values() if q.kind is not PathKind.LINE)
                    + ")")
        wp = wn.str_()
        if not wp or not wp.replace("_", "").isalnum():
            wn.fail(f"expected a flight-plan waypoint name, got {wp!r}")
        centres[key] = wp
    for p in paths.values():
        if p.name in flown and p.kind is not PathKind.LINE and p.name not in centres:
            cn.fail(f"path {p.name!r} has no centre waypoint: on a Paparazzi fixed-wing the "
                    "ellipse's centre is the flight plan's waypoint (it cannot be moved "
                    "over MAVLink), and the mission must say which one")
    n.done()
    return PaparazziSpec(blocks=blocks, settings=settings, centres=centres)
