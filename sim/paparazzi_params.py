"""Paparazzi's settings as its MAVLink module serves them as parameters: a pure model.

docs/paparazzi.md, rows "Parameter names", "The lookup", "PARAM_SET", "PARAM_REQUEST_READ"
and "PARAM_REQUEST_LIST". Written from reading ``sw/tools/generators/gen_settings.ml``
(``print_dl_settings``) and ``sw/airborne/modules/datalink/mavlink.c``
(``settings_idx_from_param_id``, ``mavlink_common_message_handler``); no code of theirs.

* Each ``dl_setting`` of the airframe is one parameter, its index its place in the
  flattened list; the name is the ``var`` split on runs of ``_`` and ``.``, each part cut to
  three characters, joined with ``_`` and cut at 16 (``short_name``).
* The lookup stops at the first earlier name that is a proper prefix of the id asked for,
  and at a 16-character name equal to it, and then finds nothing (-1): so with the GVF's
  settings, ``gvf_ell_par_alp`` (alpha) is never found, because ``gvf_ell_par_a`` comes first.
* PARAM_SET is taken for target system AC_ID, a found name, type REAL32 and a finite value;
  it answers one PARAM_VALUE with the value read back. Anything else gets no answer at all.

No I/O, no clock: the SITL profile moves the messages and paces PARAM_REQUEST_LIST.
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

from pymavlink.dialects.v20 import ardupilotmega as mav

REAL32 = mav.MAV_PARAM_TYPE_REAL32
NAME_LEN = 16
"""MAVLink's param_id is 16 bytes, NUL-terminated only when shorter."""

# The GVF modules' dl_settings, in their files' order (docs/paparazzi.md row "The ellipse").
GVF_MODULE_SETTINGS: tuple[str, ...] = (
    "gvf_control.s",
    "gvf_ellipse_par.ke", "gvf_ellipse_par.kn", "gvf_ellipse_par.a", "gvf_ellipse_par.b",
    "gvf_ellipse_par.alpha",
    "gvf_line_par.ke", "gvf_line_par.kn", "gvf_line_par.heading",
    "gvf_segment_par.d1", "gvf_segment_par.d2",
    "gvf_sin_par.ke", "gvf_sin_par.kn", "gvf_sin_par.alpha", "gvf_sin_par.w",
    "gvf_sin_par.off", "gvf_sin_par.A",
)
"""``conf/modules/gvf_module.xml`` (trajectories/)."""

GVF_CLASSIC_SETTINGS: tuple[str, ...] = (
    "gvf_control.s", "gvf_control.align", "gvf_control.speed", *GVF_MODULE_SETTINGS[1:])
"""``conf/modules/gvf_classic.xml`` (nav/): two rotorcraft settings more in Control."""

GVF_ELLIPSE_DEFAULTS: Mapping[str, float] = {
    "gvf_ellipse_par.ke": 1.0, "gvf_ellipse_par.kn": 1.0, "gvf_ellipse_par.a": 80.0,
    "gvf_ellipse_par.b": 80.0, "gvf_ellipse_par.alpha": 0.0,
}
"""``gvf_ellipse.c``'s GVF_ELLIPSE_KE, _KN, _A, _B, _ALPHA defaults (alpha used as radians)."""

_SEPARATORS = re.compile(r"[_.]+")


def short_name(var: str) -> str:
    """The parameter name gen_settings makes of a setting's ``var``."""
    parts = [p for p in _SEPARATORS.split(var) if p]  # separators at the ends give no part
    if not parts:
        raise ValueError(f"no name in setting var {var!r}")  # the generator raises too
    return "_".join(p[:3] for p in parts)[:NAME_LEN]


def _wire_id(param_id: str | bytes) -> bytes:
    """A param_id as the 16 bytes of the MAVLink field: cut at 16, NUL-padded."""
    raw = param_id.encode("latin-1") if isinstance(param_id, str) else bytes(param_id)
    return raw[:NAME_LEN].ljust(NAME_LEN, b"\0")


@dataclass(frozen=True, slots=True)
class ParamValue:
    """The PARAM_VALUE the module sends: always REAL32, the count is NB_SETTING."""

    param_id: str
    param_value: float
    param_type: int
    param_count: int
    param_index: int


class ParamTable:
    """An airframe's settings, their values, and the module's parameter handlers."""

    def __init__(self, variables: Sequence[str], ac_id: int,
                 values: Mapping[str, float] | None = None) -> None:
        if not variables:
            raise ValueError("an airframe has at least one setting")
        self.variables: tuple[str, ...] = tuple(variables)
        self.names: tuple[str, ...] = tuple(short_name(v) for v in self.variables)
        self.ac_id = ac_id
        given = dict(values or {})
        # A var listed twice is one C variable: both indices read and write it.
        self._store: dict[str, float] = {v: float(given.get(v, 0.0)) for v in self.variables}
        # mavlink_param_names[i] is char[16 + 1]: the name, NUL-padded, byte 16 always NUL.
        self._c_names: tuple[bytes, ...] = tuple(
            n.encode("latin-1").ljust(NAME_LEN + 1, b"\0") for n in self.names)

    @property
    def count(self) -> int:
        """NB_SETTING."""
        return len(self.variables)

    def value(self, index: int) -> float:
        """settings_get_value(index)."""
        return self._store[self.variables[index]]

    def assign(self, var: str, value: float) -> None:
        """The on-board code's own assignment to a setting's variable (e.g.
        ``gvf_set_direction``); a variable the airframe does not list is ignored."""
        if var in self._store:
            self._store[var] = float(value)

    def lookup(self, param_id: str | bytes) -> int:
        """settings_idx_from_param_id: the index, or -1.

        docs/paparazzi.md row "The lookup": for each name in order, compare byte by byte
        up to 16; a difference ends the comparison, an equal NUL is a match. Where the
        comparison ended, a NUL in the name ends the whole search with -1: an earlier name
        that is a proper prefix of ``param_id``, or a 16-character name equal to it.
        """
        wanted = _wire_id(param_id)
        for i, name in enumerate(self._c_names):
            j = 0
            while j < NAME_LEN:
                if name[j] != wanted[j]:
                    break
                if name[j] == 0:
                    return i
                j += 1
            if name[j] == 0:
                return -1
        return -1

    def _answer(self, index: int) -> ParamValue:
        return ParamValue(self.names[index], self.value(index), REAL32, self.count, index)

    def param_set(self, target_system: int, param_id: str | bytes, param_value: float,
                  param_type: int) -> ParamValue | None:
        """PARAM_SET: the PARAM_VALUE answered, or None for no answer (nothing written).

        docs/paparazzi.md row "PARAM_SET": only for ``(uint8_t) target_system == AC_ID``
        (the component is not checked), a name found, REAL32 and a finite value.
        """
        if target_system & 0xFF != self.ac_id:
            return None
        index = self.lookup(param_id)
        if index < 0:
            return None
        if param_type != REAL32 or not math.isfinite(param_value):
            return None
        self._store[self.variables[index]] = float(param_value)  # DlSetting: var = value
        return self._answer(index)

    def request_read(self, param_id: str | bytes, param_index: int) -> ParamValue | None:
        """PARAM_REQUEST_READ (no target check): by name when ``param_index`` is -1.

        docs/paparazzi.md row "PARAM_REQUEST_READ". An index past the list is not checked
        by the firmware (it reads past its array); the model answers nothing for it.
        """
        index = self.lookup(param_id) if param_index == -1 else param_index
        if index < 0 or index >= self.count:
            return None
        return self._answer(index)

    def request_list(self) -> tuple[ParamValue, ...]:
        """PARAM_REQUEST_LIST (no target check): every setting in index order.

        docs/paparazzi.md row "PARAM_REQUEST_LIST": the firmware sends them one every
        second 10 Hz cycle; the pacing is the caller's.
        """
        return tuple(self._answer(i) for i in range(self.count))
