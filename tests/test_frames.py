"""companion.frames: ENU/FLU <-> NED/FRD and geodetic <-> local, against matrices, known vectors
and independent formulas (haversine distance and bearing)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from companion import frames as fr
from companion.guidance.rotations import euler_to_quat, quat_multiply, quat_to_dcm

finite = st.floats(-1e4, 1e4, allow_nan=False)
vec3 = st.tuples(finite, finite, finite).map(np.array)
angle = st.floats(-10.0, 10.0, allow_nan=False)
unit_quat = (
    st.tuples(*[st.floats(-1, 1, allow_nan=False)] * 4)
    .filter(lambda q: np.linalg.norm(q) > 0.1)
    .map(lambda q: np.array(q) / np.linalg.norm(q))
)


def same_rotation(q1, q2, tol=1e-9) -> bool:
    return abs(abs(float(np.dot(q1, q2))) - 1.0) < tol


# --- vectors ---------------------------------------------------------------------------
def test_known_vectors():
    east, north, up = np.eye(3)
    assert np.allclose(fr.enu_to_ned(east), [0, 1, 0])  # east = NED y
    assert np.allclose(fr.enu_to_ned(north), [1, 0, 0])  # north = NED x
    assert np.allclose(fr.enu_to_ned(up), [0, 0, -1])  # up = -NED z
    assert np.allclose(fr.ned_to_enu([1.0, 2.0, -3.0]), [2.0, 1.0, 3.0])
    assert np.allclose(fr.flu_to_frd([1.0, 1.0, 1.0]), [1.0, -1.0, -1.0])
    assert np.allclose(fr.rates_flu_to_frd([0.1, 0.2, 0.3]), [0.1, -0.2, -0.3])
    assert np.allclose(fr.enu_to_ned(np.eye(3)), fr.M_ENU_NED.T)  # row-wise, broadcasts


@given(vec3)
def test_vector_round_trips(v):
    assert np.allclose(fr.ned_to_enu(fr.enu_to_ned(v)), v)
    assert np.allclose(fr.frd_to_flu(fr.flu_to_frd(v)), v)
    assert np.allclose(fr.enu_to_ned(v), fr.M_ENU_NED @ v)
    assert np.allclose(fr.flu_to_frd(v), fr.F_FRD_FLU @ v)


# --- yaw -------------------------------------------------------------------------------
def test_yaw_known_values():
    assert fr.yaw_enu_to_ned(0.0) == pytest.approx(math.pi / 2)  # facing east: heading 90
    assert fr.yaw_enu_to_ned(math.pi / 2) == pytest.approx(0.0)  # facing north: heading 0
    assert fr.yaw_enu_to_ned(math.pi) == pytest.approx(-math.pi / 2)  # west: heading 270
    assert fr.yaw_ned_to_enu(math.radians(30)) == pytest.approx(math.radians(60))
    assert fr.yaw_rate_enu_to_ned(0.3) == pytest.approx(-0.3)


@given(angle)
def test_yaw_round_trip_and_wrap(a):
    out = fr.yaw_ned_to_enu(fr.yaw_enu_to_ned(a))
    assert -math.pi <= float(fr.yaw_enu_to_ned(a)) < math.pi
    assert math.isclose(math.cos(out), math.cos(a), abs_tol=1e-9)
    assert math.isclose(math.sin(out), math.sin(a), abs_tol=1e-9)


# --- quaternions -----------------------------------------------------------------------
def test_quaternion_formula_is_the_product_of_the_axis_changes():
    q = np.array([0.9, 0.1, -0.3, 0.2])
    q /= np.linalg.norm(q)
    prod = quat_multiply(quat_multiply(fr.Q_ENU_TO_NED, q), fr.Q_FLU_TO_FRD)
    assert same_rotation(fr.quat_enu_flu_to_ned_frd(q), prod)


@given(unit_quat)
def test_quaternion_matrix_consistency(q):
    """R(q_ned_frd) = M R(q_enu_flu) F, derived with matrices, for any attitude."""
    q_ned = fr.quat_enu_flu_to_ned_frd(q)
    assert np.isclose(np.linalg.norm(q_ned), 1.0)
    assert q_ned[0] >= 0.0
    r_ned = quat_to_dcm(q_ned)
    assert np.allclose(r_ned, fr.M_ENU_NED @ quat_to_dcm(q) @ fr.F_FRD_FLU, atol=1e-9)
    # a body vector seen in NED equals the ENU view converted
    v_flu = np.array([0.3, -1.2, 2.0])
    assert np.allclose(r_ned @ fr.flu_to_frd(v_flu), fr.enu_to_ned(quat_to_dcm(q) @ v_flu))
    assert same_rotation(fr.quat_ned_frd_to_enu_flu(q_ned), q)


def test_identity_attitudes():
    # level, facing east (ENU identity) = heading 90 deg in NED
    q_ned = fr.quat_enu_flu_to_ned_frd([1.0, 0.0, 0.0, 0.0])
    assert np.allclose(fr.euler_from_quat_ned_frd(q_ned), [0.0, 0.0, math.pi / 2])
    # level, facing north in NED (identity) = ENU yaw 90 deg
    q_enu = fr.quat_ned_frd_to_enu_flu([1.0, 0.0, 0.0, 0.0])
    assert same_rotation(q_enu, [math.cos(math.pi / 4), 0.0, 0.0, math.sin(math.pi / 4)])


def test_30_degree_yaw_known_attitude():
    """Heading 30 deg (NED, clockwise from north) is ENU yaw 60 deg; nose points to
    (east, north) = (sin 30, cos 30)."""
    q_ned = fr.quat_from_euler_ned_frd(0.0, 0.0, math.radians(30))
    assert np.allclose(q_ned, [math.cos(math.radians(15)), 0, 0, math.sin(math.radians(15))])
    q_enu = fr.quat_ned_frd_to_enu_flu(q_ned)
    assert same_rotation(q_enu, euler_to_quat([0.0, 0.0, math.radians(60)]))
    nose_enu = quat_to_dcm(q_enu) @ [1.0, 0.0, 0.0]
    assert np.allclose(nose_enu, [0.5, math.sqrt(3) / 2, 0.0])
    assert np.allclose(quat_to_dcm(q_ned) @ [1.0, 0.0, 0.0], fr.enu_to_ned(nose_enu))
    assert np.allclose(fr.euler_from_quat_ned_frd(q_ned), [0.0, 0.0, math.radians(30)])


def test_roll_and_pitch_meaning():
    # NED pitch +10 deg = nose up; in ENU/FLU that is pitch -10 deg
    q_ned = fr.quat_from_euler_ned_frd(0.0, math.radians(10), 0.0)
    nose_ned = quat_to_dcm(q_ned) @ [1.0, 0.0, 0.0]
    assert nose_ned[2] < 0.0  # up is -z in NED
    e_enu = np.array([0.0, -math.radians(10), math.pi / 2])
    assert same_rotation(fr.quat_ned_frd_to_enu_flu(q_ned), euler_to_quat(e_enu))
    # NED roll +10 deg = right wing down, the same in FLU
    q_ned = fr.quat_from_euler_ned_frd(math.radians(10), 0.0, 0.0)
    right_wing_ned = quat_to_dcm(q_ned) @ [0.0, 1.0, 0.0]
    assert right_wing_ned[2] > 0.0


@given(st.floats(-3.0, 3.0), st.floats(-1.5, 1.5), st.floats(-3.1, 3.1))
def test_euler_conversion_matches_quaternion(roll, pitch, yaw):
    q_enu = euler_to_quat([roll, pitch, yaw])
    e_ned = fr.euler_from_quat_ned_frd(fr.quat_enu_flu_to_ned_frd(q_enu))
    expect = fr.euler_enu_flu_to_ned_frd([roll, pitch, yaw])
    assert same_rotation(fr.quat_from_euler_ned_frd(*e_ned), fr.quat_from_euler_ned_frd(*expect))
    assert np.allclose(
        fr.quat_from_euler_ned_frd(*e_ned), fr.quat_enu_flu_to_ned_frd(q_enu), atol=1e-9
    )


# --- geodetic --------------------------------------------------------------------------
HOME = fr.MapProjection(47.397742, 8.545594, 488.0)  # PX4 SITL default home (Zurich)


def haversine_m(lat1, lon1, lat2, lon2) -> float:
    p1, p2 = math.radians(lat1), math.radians(lat2)
    dp, dl = p2 - p1, math.radians(lon2 - lon1)
    a = math.sin(dp / 2) ** 2 + math.cos(p1) * math.cos(p2) * math.sin(dl / 2) ** 2
    return 2 * fr.EARTH_RADIUS_M * math.asin(math.sqrt(a))


def bearing_deg(lat1, lon1, lat2, lon2) -> float:
    p1, p2, dl = math.radians(lat1), math.radians(lat2), math.radians(lon2 - lon1)
    y = math.sin(dl) * math.cos(p2)
    x = math.cos(p1) * math.sin(p2) - math.sin(p1) * math.cos(p2) * math.cos(dl)
    return math.degrees(math.atan2(y, x)) % 360.0


def test_known_offsets():
    lat, lon, alt = HOME.enu_to_geodetic([0.0, 100.0, 5.0])  # 100 m north, 5 m up
    assert lat - HOME.ref_lat_deg == pytest.approx(
        math.degrees(100.0 / fr.EARTH_RADIUS_M), rel=1e-9
    )
    assert lon == pytest.approx(HOME.ref_lon_deg, abs=1e-12)
    assert alt == pytest.approx(493.0)
    lat, lon, _ = HOME.enu_to_geodetic([100.0, 0.0, 0.0])  # 100 m east
    assert haversine_m(HOME.ref_lat_deg, HOME.ref_lon_deg, lat, lon) == pytest.approx(
        100.0, abs=1e-6
    )
    assert bearing_deg(HOME.ref_lat_deg, HOME.ref_lon_deg, lat, lon) == pytest.approx(
        90.0, abs=1e-9
    )
    assert lon - HOME.ref_lon_deg == pytest.approx(
        math.degrees(100.0 / (fr.EARTH_RADIUS_M * math.cos(math.radians(HOME.ref_lat_deg)))),
        rel=1e-6,
    )
    lat_e7, lon_e7, alt_mm = HOME.enu_to_global_int([0.0, 0.0, 0.0])
    assert (int(lat_e7), int(lon_e7), int(alt_mm)) == (473977420, 85455940, 488000)


@settings(max_examples=200)
@given(
    st.floats(-5000, 5000),
    st.floats(-5000, 5000),
    st.floats(-100, 500),
    st.floats(-80, 80),
    st.floats(-179, 179),
)
def test_geodetic_round_trip_and_distance(east, north, up, lat0, lon0):
    proj = fr.MapProjection(lat0, lon0, 100.0)
    g = proj.enu_to_geodetic([east, north, up])
    back = proj.geodetic_to_enu(*g)
    assert np.allclose(back, [east, north, up], atol=1e-6)
    # azimuthal equidistant: great-circle distance from the reference is preserved
    d = haversine_m(lat0, lon0, g[0], g[1])
    assert d == pytest.approx(math.hypot(east, north), abs=1e-4)
    ned = proj.geodetic_to_ned(*g)
    assert np.allclose(ned, [north, east, -up], atol=1e-6)


def test_shifted_reference_agrees_to_millimetres():
    origin = np.array([40.0, -25.0, 0.0])
    other = HOME.shifted(origin)
    p = np.array([55.0, 10.0, 3.0])
    local = other.geodetic_to_enu(*HOME.enu_to_geodetic(p))
    assert np.allclose(local, p - origin, atol=2e-3)


def test_bad_reference_rejected():
    with pytest.raises(ValueError):
        fr.MapProjection(95.0, 0.0)


@given(unit_quat, st.floats(-20000, 20000), st.floats(-20000, 20000))
def test_scalar_forms_equal_array_forms(q, north, east):
    q_ned = fr.quat_enu_flu_to_ned_frd(q)
    assert np.allclose(fr.scalar_quat_enu_flu_to_ned_frd(*q), q_ned, atol=1e-12)
    assert np.allclose(
        fr.scalar_euler_from_quat(*q_ned), fr.euler_from_quat_ned_frd(q_ned), atol=1e-9
    )
    lat0, lon0 = math.radians(HOME.ref_lat_deg), math.radians(HOME.ref_lon_deg)
    assert np.allclose(
        fr.scalar_map_reproject(lat0, lon0, north, east), HOME.reproject(north, east), atol=1e-12
    )
    assert fr.scalar_map_reproject(lat0, lon0, 0.0, 0.0) == pytest.approx(
        (HOME.ref_lat_deg, HOME.ref_lon_deg)
    )
