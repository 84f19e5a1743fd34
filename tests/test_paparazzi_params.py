"""The pure model of Paparazzi's MAVLink parameter interface (sim/paparazzi_params.py).

Each test cites the docs/paparazzi.md row it checks.
"""

from __future__ import annotations

import math

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mav

from emplan_sim.paparazzi_params import (
    GVF_CLASSIC_SETTINGS,
    GVF_ELLIPSE_DEFAULTS,
    GVF_MODULE_SETTINGS,
    REAL32,
    ParamTable,
    short_name,
)

AC_ID = 7


def gvf_table() -> ParamTable:
    return ParamTable(GVF_MODULE_SETTINGS, AC_ID, GVF_ELLIPSE_DEFAULTS)


def test_short_names_as_the_generator_makes_them() -> None:
    """docs/paparazzi.md row: Parameter names (gen_settings.ml, print_dl_settings)."""
    assert short_name("gvf_ellipse_par.a") == "gvf_ell_par_a"
    assert short_name("gvf_ellipse_par.b") == "gvf_ell_par_b"
    assert short_name("gvf_ellipse_par.alpha") == "gvf_ell_par_alp"
    assert short_name("gvf_control.s") == "gvf_con_s"
    assert short_name("gvf_sin_par.A") == "gvf_sin_par_A"  # case kept
    # 22 characters before the cut at 16
    assert short_name("v_ctl_auto_throttle_cruise_throttle") == "v_ctl_aut_thr_cr"
    # a run of separators is one; separators at the ends make no part
    assert short_name("_nav__radius.") == "nav_rad"
    assert short_name("fp_pitch") == "fp_pit"  # a part shorter than 3 kept whole


def test_generated_headers_names() -> None:
    """docs/paparazzi.md row: Parameter names. Pairs of SETTINGS_NAMES and
    SETTINGS_NAMES_SHORT as generated headers in the index hold them."""
    generated = {
        "imu.body_to_imu.eulers_f.phi": "imu_bod_to_imu_e",
        "imu.b2i_set_current": "imu_b2i_set_cur",
        "multi_gps_mode": "mul_gps_mod",
        "nav_climb_vspeed": "nav_cli_vsp",
        "nav_descend_vspeed": "nav_des_vsp",
        "viewvideo.use_rtp": "vie_use_rtp",
        "video_capture_record_video": "vid_cap_rec_vid",
        "autopilot.mode": "aut_mod",
    }
    for var, name in generated.items():
        assert short_name(var) == name, var


def test_gvf_module_ellipse_settings() -> None:
    """docs/paparazzi.md row: The ellipse (gvf_module.xml's order: a before alpha)."""
    t = gvf_table()
    assert t.names[:6] == ("gvf_con_s", "gvf_ell_par_ke", "gvf_ell_par_kn", "gvf_ell_par_a",
                           "gvf_ell_par_b", "gvf_ell_par_alp")
    assert [t.value(i) for i in range(1, 6)] == [1.0, 1.0, 80.0, 80.0, 0.0]
    assert t.count == len(GVF_MODULE_SETTINGS) == 17


def test_alpha_stops_at_the_earlier_prefix_a() -> None:
    """docs/paparazzi.md row: The lookup. gvf_ell_par_a (index 3) is a prefix of
    gvf_ell_par_alp (index 5): the search stops there and finds nothing; it does not land
    on gvf_ell_par_a (the issue's reading)."""
    t = gvf_table()
    assert t.lookup("gvf_ell_par_a") == 3
    assert t.lookup("gvf_ell_par_b") == 4
    assert t.lookup("gvf_ell_par_alp") == -1
    # with alpha listed first, it is found and a still is
    swapped = ParamTable(["gvf_ellipse_par.alpha", "gvf_ellipse_par.a"], AC_ID)
    assert swapped.lookup("gvf_ell_par_alp") == 0
    assert swapped.lookup("gvf_ell_par_a") == 1


def test_sixteen_character_names_are_never_found() -> None:
    """docs/paparazzi.md row: The lookup. A 16-character name equal to the id asked for
    ends the search with -1; one that differs is passed over."""
    t = ParamTable(["v_ctl_auto_throttle_cruise_throttle", "nav_radius",
                    "v_ctl_auto_throttle_pgain"], AC_ID)
    assert t.names == ("v_ctl_aut_thr_cr", "nav_rad", "v_ctl_aut_thr_pg")
    assert len(t.names[0]) == 16
    assert t.lookup("v_ctl_aut_thr_cr") == -1
    assert t.lookup("v_ctl_aut_thr_pg") == -1
    assert t.lookup("nav_rad") == 1  # the 16-character name before it does not stop it
    # a 15-character name is found
    t15 = ParamTable(["vid_cap_rec_vid", "x"], AC_ID)
    assert len(t15.names[0]) == 15
    assert t15.lookup("vid_cap_rec_vid") == 0


def test_a_prefix_anywhere_earlier_stops_the_search() -> None:
    """docs/paparazzi.md row: The lookup. In gvf_classic.xml, gvf_con_s (index 0) blocks
    gvf_con_spe (index 2) but not gvf_con_ali (index 1) nor the ellipse; and a prefix in
    another module's settings listed earlier blocks a GVF name."""
    c = ParamTable(GVF_CLASSIC_SETTINGS, AC_ID)
    assert c.names[:3] == ("gvf_con_s", "gvf_con_ali", "gvf_con_spe")
    assert c.lookup("gvf_con_s") == 0
    assert c.lookup("gvf_con_ali") == 1
    assert c.lookup("gvf_con_spe") == -1
    assert c.lookup("gvf_ell_par_b") == 6
    other = ParamTable(["gvf.e", *GVF_MODULE_SETTINGS], AC_ID)  # "gvf_e"
    assert other.lookup("gvf_ell_par_b") == -1
    assert other.lookup("gvf_con_s") == 1


def test_duplicates_find_the_first() -> None:
    """docs/paparazzi.md row: The lookup (names are not made unique)."""
    t = ParamTable(["nav.radius", "nav_radius"], AC_ID, {"nav.radius": 50.0,
                                                         "nav_radius": 70.0})
    assert t.names == ("nav_rad", "nav_rad")
    assert t.lookup("nav_rad") == 0
    answer = t.param_set(AC_ID, "nav_rad", 60.0, REAL32)
    assert answer is not None
    assert answer.param_index == 0
    assert (t.value(0), t.value(1)) == (60.0, 70.0)


def test_param_set_answers_with_the_value_read_back() -> None:
    """docs/paparazzi.md row: PARAM_SET (one PARAM_VALUE: own name, value, REAL32,
    NB_SETTING, index)."""
    t = gvf_table()
    answer = t.param_set(AC_ID, "gvf_ell_par_a", 120.0, REAL32)
    assert answer is not None
    assert (answer.param_id, answer.param_value, answer.param_type, answer.param_count,
            answer.param_index) == ("gvf_ell_par_a", 120.0, mav.MAV_PARAM_TYPE_REAL32, 17, 3)
    assert t.value(3) == 120.0
    # no range clamp on board: the settings' MAX 150 is the GCS slider's
    big = t.param_set(AC_ID, "gvf_ell_par_b", 400.0, REAL32)
    assert big is not None
    assert big.param_value == 400.0


def test_param_set_needs_ac_id_and_real32() -> None:
    """docs/paparazzi.md row: PARAM_SET (target system AC_ID, REAL32; else silence)."""
    t = gvf_table()
    assert t.param_set(AC_ID + 1, "gvf_ell_par_a", 120.0, REAL32) is None
    assert t.param_set(0, "gvf_ell_par_a", 120.0, REAL32) is None  # no broadcast
    assert t.param_set(AC_ID + 256, "gvf_ell_par_a", 120.0, REAL32) is not None  # uint8_t
    t.param_set(AC_ID, "gvf_ell_par_a", 80.0, REAL32)
    for other in (mav.MAV_PARAM_TYPE_INT32, mav.MAV_PARAM_TYPE_UINT8,
                  mav.MAV_PARAM_TYPE_REAL64):
        assert t.param_set(AC_ID, "gvf_ell_par_a", 100.0, other) is None
    assert t.value(3) == 80.0


def test_param_set_on_alpha_is_dropped_unanswered() -> None:
    """docs/paparazzi.md row: PARAM_SET and row The lookup: alpha is not found, so
    nothing is written (neither alpha nor a) and nothing is answered."""
    t = gvf_table()
    assert t.param_set(AC_ID, "gvf_ell_par_alp", 0.5, REAL32) is None
    assert t.value(5) == 0.0  # alpha
    assert t.value(3) == 80.0  # a, where the reading would have written 0.5


def test_param_set_drops_nan_and_inf() -> None:
    """docs/paparazzi.md row: PARAM_SET (not NaN, not infinite)."""
    t = gvf_table()
    for bad in (math.nan, math.inf, -math.inf):
        assert t.param_set(AC_ID, "gvf_ell_par_b", bad, REAL32) is None
    assert t.value(4) == 80.0


def test_request_read_by_name_and_by_index() -> None:
    """docs/paparazzi.md row: PARAM_REQUEST_READ (no target check; -1 by name; alpha
    readable by its index only)."""
    t = gvf_table()
    by_name = t.request_read("gvf_ell_par_b", -1)
    assert by_name is not None
    assert (by_name.param_index, by_name.param_value) == (4, 80.0)
    assert t.request_read("gvf_ell_par_alp", -1) is None
    alpha = t.request_read("", 5)
    assert alpha is not None
    assert (alpha.param_id, alpha.param_index, alpha.param_count) == ("gvf_ell_par_alp", 5, 17)
    by_index = t.request_read("gvf_ell_par_b", 3)  # the index wins over the name
    assert by_index is not None
    assert by_index.param_id == "gvf_ell_par_a"
    assert t.request_read("gvf_ell_par_b", -2) is None
    assert t.request_read("", 17) is None
    assert t.request_read("no_such", -1) is None


def test_request_list_is_every_setting_in_order() -> None:
    """docs/paparazzi.md row: PARAM_REQUEST_LIST."""
    t = gvf_table()
    listed = t.request_list()
    assert [p.param_index for p in listed] == list(range(17))
    assert tuple(p.param_id for p in listed) == t.names
    assert {p.param_count for p in listed} == {17}
    assert {p.param_type for p in listed} == {REAL32}
    assert listed[3].param_value == 80.0


def test_param_id_is_the_16_byte_field() -> None:
    """docs/paparazzi.md row: The lookup (the id compared as MAVLink's 16 bytes)."""
    t = gvf_table()
    assert t.lookup(b"gvf_ell_par_a\0\0\0") == 3
    assert t.lookup("gvf_ell_par_a" + "x" * 10) == -1  # a prefix stop, not a match
    with pytest.raises(ValueError, match="no name"):
        short_name("_.")
