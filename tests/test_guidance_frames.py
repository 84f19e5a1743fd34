"""lat/lon ↔ local NED: hand-computed cases, round trips, accuracy within 10 km."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.integrate import quad

from emplan_mav.core.guidance.frames import (
    WGS84_A_M,
    WGS84_E2,
    LocalFrame,
    ecef_to_geodetic,
    geodetic_to_ecef,
)

SETTINGS = settings(max_examples=80, deadline=None, derandomize=True, database=None)


def test_ecef_of_reference_points() -> None:
    b = WGS84_A_M * (1.0 - 1.0 / 298.257223563)  # 6356752.314245 m
    np.testing.assert_allclose(geodetic_to_ecef(0.0, 0.0, 0.0), (WGS84_A_M, 0.0, 0.0),
                               atol=1e-9)
    np.testing.assert_allclose(geodetic_to_ecef(90.0, 0.0, 0.0), (0.0, 0.0, b), atol=1e-6)
    np.testing.assert_allclose(geodetic_to_ecef(0.0, 90.0, 100.0),
                               (0.0, WGS84_A_M + 100.0, 0.0), atol=1e-6)
    assert b == pytest.approx(6356752.314245, abs=1e-6)


def test_equator_hand_computed_case() -> None:
    """0.01° east along the equator: east = a·sin(Δλ), down = a·(1 − cos Δλ)."""
    frame = LocalFrame(0.0, 0.0, 0.0)
    ned = frame.to_ned(0.0, 0.01, 0.0)
    dl = math.radians(0.01)
    assert ned[0] == pytest.approx(0.0, abs=1e-9)
    assert ned[1] == pytest.approx(1113.194902, abs=1e-5)  # a·Δλ − a·Δλ³/6
    assert ned[1] == pytest.approx(WGS84_A_M * math.sin(dl), abs=1e-7)
    assert ned[2] == pytest.approx(0.0971446, abs=1e-6)    # a·Δλ²/2
    # the origin maps to zero, and altitude is −down at the origin
    np.testing.assert_allclose(frame.to_ned(0.0, 0.0, 0.0), np.zeros(3), atol=1e-9)
    np.testing.assert_allclose(frame.to_ned(0.0, 0.0, 123.0), [0.0, 0.0, -123.0],
                               atol=1e-9)


@pytest.mark.parametrize("lat0", [-60.0, 0.0, 45.0, 70.0])
def test_north_along_a_meridian_is_the_meridian_arc(lat0: float) -> None:
    """A point 10 km north at the origin's altitude h: 'north' equals the meridian arc
    ∫(M + h) dφ to < 5 cm and 'down' the curvature drop arc²/(2(M + h))."""
    frame = LocalFrame(lat0, 12.5, 200.0)
    dlat = 10_000.0 / 111_000.0

    def merid(phi: float) -> float:
        return float(WGS84_A_M * (1 - WGS84_E2) / (1 - WGS84_E2 * math.sin(phi) ** 2) ** 1.5)

    arc, _ = quad(lambda phi: merid(phi) + 200.0, math.radians(lat0),
                  math.radians(lat0 + dlat), epsabs=1e-9)
    ned = frame.to_ned(lat0 + dlat, 12.5, 200.0)
    m0 = merid(math.radians(lat0)) + 200.0
    assert ned[0] == pytest.approx(arc, abs=0.05)
    assert ned[1] == pytest.approx(0.0, abs=1e-6)
    assert ned[2] == pytest.approx(arc**2 / (2 * m0), abs=0.05)


@SETTINGS
@given(st.floats(-85.0, 85.0), st.floats(-180.0, 180.0), st.floats(-100.0, 4000.0),
       st.floats(-10_000.0, 10_000.0), st.floats(-10_000.0, 10_000.0),
       st.floats(-2000.0, 500.0))
def test_round_trip_within_10_km(lat0: float, lon0: float, alt0: float, n: float, e: float,
                                 d: float) -> None:
    frame = LocalFrame(lat0, lon0, alt0)
    lat, lon, alt = frame.to_geodetic(np.array([n, e, d]))
    np.testing.assert_allclose(frame.to_ned(lat, lon, alt), [n, e, d], atol=1e-5)
    # and geodetic → NED → geodetic
    lat2, lon2, alt2 = frame.to_geodetic(frame.to_ned(lat, lon, alt))
    assert lat2 == pytest.approx(lat, abs=1e-10)
    assert math.remainder(lon2 - lon, 360.0) == pytest.approx(0.0, abs=1e-10)
    assert alt2 == pytest.approx(alt, abs=1e-5)


@SETTINGS
@given(st.floats(-89.9, 89.9), st.floats(-180.0, 180.0), st.floats(-500.0, 20_000.0))
def test_ecef_inversion(lat: float, lon: float, alt: float) -> None:
    lat2, lon2, alt2 = ecef_to_geodetic(*geodetic_to_ecef(lat, lon, alt))
    assert lat2 == pytest.approx(lat, abs=1e-11)
    assert math.remainder(lon2 - lon, 360.0) == pytest.approx(0.0, abs=1e-11)
    assert alt2 == pytest.approx(alt, abs=1e-6)


@SETTINGS
@given(st.floats(-85.0, 85.0), st.floats(-180.0, 180.0), st.floats(-0.09, 0.09),
       st.floats(-0.09, 0.09))
def test_ned_norm_is_the_ecef_chord(lat0: float, lon0: float, dlat: float,
                                    dlon: float) -> None:
    """The NED rotation is orthonormal: |ned| equals the straight-line ECEF distance."""
    frame = LocalFrame(lat0, lon0, 50.0)
    lat, lon = lat0 + dlat, lon0 + dlon
    ned = frame.to_ned(lat, lon, 80.0)
    chord = math.dist(geodetic_to_ecef(lat0, lon0, 50.0), geodetic_to_ecef(lat, lon, 80.0))
    assert float(np.linalg.norm(ned)) == pytest.approx(chord, abs=1e-6)


def test_east_is_east_and_down_is_down() -> None:
    frame = LocalFrame(47.0, 8.0, 400.0)
    ned = frame.to_ned(47.0, 8.001, 400.0)
    assert ned[1] > 70.0
    assert abs(ned[0]) < 0.01
    assert frame.to_ned(47.0, 8.0, 300.0)[2] == pytest.approx(100.0, abs=1e-9)


def test_invalid_origin() -> None:
    with pytest.raises(ValueError, match="lat"):
        LocalFrame(91.0, 0.0, 0.0)
