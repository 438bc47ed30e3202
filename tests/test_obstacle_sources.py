"""Obstacle sources (companion/obstacle_sources.py) against hand-made MAVLink messages with
known answers: frames, units, validity flags, stale traffic, no-data values, garbage; and the
simulated range sensor (sim_bridge.world.range_scan) read back through the adapter."""

from __future__ import annotations

import math

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mav

from companion import frames
from companion import obstacle_sources as src
from companion.scenario import ObstacleSpec
from sim_bridge.world import ObstacleWorld, range_scan

HOME = frames.MapProjection(47.397742, 8.545594, 488.0)
ENC = mav.MAVLink(None, 1, 1)
ALL_FLAGS = (
    src.ADSB_VALID_COORDS
    | src.ADSB_VALID_ALTITUDE
    | src.ADSB_VALID_HEADING
    | src.ADSB_VALID_VELOCITY
    | src.ADSB_VERTICAL_VELOCITY_VALID
)


def adsb(enu=(50.0, 100.0, 30.0), course_deg=90.0, speed=10.0, climb=1.0, tslc=0, **kw):
    lat, lon, alt = HOME.enu_to_geodetic(np.array(enu)).tolist()
    fields = dict(
        ICAO_address=0xABCDEF,
        lat=round(lat * 1e7),
        lon=round(lon * 1e7),
        altitude_type=src.ADSB_ALTITUDE_GEOMETRIC,
        altitude=round(alt * 1e3),
        heading=round(course_deg * 100) % 36000,
        hor_velocity=round(speed * 100),
        ver_velocity=round(climb * 100),
        callsign=b"TEST1234",
        emitter_type=mav.ADSB_EMITTER_TYPE_LIGHT,
        tslc=tslc,
        flags=ALL_FLAGS,
        squawk=7000,
    )
    fields.update(kw)
    msg = ENC.adsb_vehicle_encode(**fields)
    return mav.MAVLink(None).decode(bytearray(msg.pack(ENC)))  # through the wire, as received


# --------------------------------------------------------------------------------- ADS-B
def test_adsb_position_velocity_and_id_in_the_swarm_frame():
    r = src.adsb_report(adsb(), HOME, 100.0, src.AdsbConfig())
    assert isinstance(r, src.Report) and r.source == "adsb" and len(r) == 1
    np.testing.assert_allclose(r.position_enu_m[0], [50.0, 100.0, 30.0], atol=0.02)
    np.testing.assert_allclose(r.velocity_enu_mps[0], [10.0, 0.0, 1.0], atol=1e-9)  # east
    assert r.ids[0] == src.ADSB_ID_BASE + 0xABCDEF and r.radius_m[0] == 4.0
    assert r.t_s == 100.0
    north = src.adsb_report(adsb(course_deg=0.0, speed=3.0), HOME, 0.0, src.AdsbConfig())
    np.testing.assert_allclose(north.velocity_enu_mps[0], [0.0, 3.0, 1.0], atol=1e-9)
    sw = src.adsb_report(adsb(course_deg=225.0, speed=2.0), HOME, 0.0, src.AdsbConfig())
    h = 2.0 / math.sqrt(2.0)
    np.testing.assert_allclose(sw.velocity_enu_mps[0], [-h, -h, 1.0], atol=1e-9)


def test_adsb_a_report_heard_earlier_is_moved_on_by_its_velocity():
    r = src.adsb_report(adsb(tslc=2), HOME, 0.0, src.AdsbConfig())
    np.testing.assert_allclose(r.position_enu_m[0], [70.0, 100.0, 32.0], atol=0.02)


@pytest.mark.parametrize(
    ("fields", "cfg", "reason"),
    [
        ({"flags": ALL_FLAGS & ~src.ADSB_VALID_COORDS}, {}, "adsb_no_position"),
        ({"flags": ALL_FLAGS & ~src.ADSB_VALID_ALTITUDE}, {}, "adsb_no_altitude"),
        ({"tslc": 3}, {}, "adsb_stale"),
        ({"tslc": 5}, {"max_tslc_s": 6.0}, None),
        ({"altitude_type": 0}, {"pressure_altitude": False}, "adsb_pressure_altitude"),
        ({"altitude_type": 0}, {}, None),
        ({"lat": 95 * 10**7}, {}, "adsb_bad_value"),
    ],
)
def test_adsb_flags_staleness_and_garbage(fields, cfg, reason):
    r = src.adsb_report(adsb(**fields), HOME, 0.0, src.AdsbConfig(**cfg))
    if reason is None:
        assert isinstance(r, src.Report)
    else:
        assert r == reason


def test_adsb_velocity_only_with_its_flags():
    no_heading = adsb(flags=ALL_FLAGS & ~src.ADSB_VALID_HEADING)
    r = src.adsb_report(no_heading, HOME, 0.0, src.AdsbConfig())
    assert np.all(np.isnan(r.velocity_enu_mps))  # the tracker estimates it
    no_climb = adsb(flags=ALL_FLAGS & ~src.ADSB_VERTICAL_VELOCITY_VALID)
    r = src.adsb_report(no_climb, HOME, 0.0, src.AdsbConfig())
    np.testing.assert_allclose(r.velocity_enu_mps[0], [10.0, 0.0, 0.0], atol=1e-9)


def test_adsb_config_is_checked():
    with pytest.raises(ValueError):
        src.AdsbConfig(radius_m=0.0)
    with pytest.raises(ValueError):
        src.AdsbConfig(max_tslc_s=float("nan"))


# ---------------------------------------------------------------------- OBSTACLE_DISTANCE
def obstacle_distance(distances_cm, frame=src.MAV_FRAME_GLOBAL, increment=5, offset=0.0,
                      lo=20, hi=1000, increment_f=0.0):  # fmt: skip
    msg = ENC.obstacle_distance_encode(
        0, mav.MAV_DISTANCE_SENSOR_LASER, list(distances_cm), increment, lo, hi,
        increment_f, offset, frame,
    )  # fmt: skip
    return mav.MAVLink(None).decode(bytearray(msg.pack(ENC)))


def clear(hi=1000):
    return np.full(72, hi + 1)


def test_range_all_clear_is_an_empty_report():
    r = src.range_report(obstacle_distance(clear()), np.zeros(3), 0.0, 5.0, src.RangeConfig())
    assert isinstance(r, src.Report) and len(r) == 0 and r.t_s == 5.0
    none = obstacle_distance(np.full(72, src.UINT16_MAX))  # no data at all: also nothing
    assert len(src.range_report(none, np.zeros(3), 0.0, 0.0, src.RangeConfig())) == 0


def test_range_one_cluster_north_in_the_global_frame():
    """Sectors 71, 0, 1 (355, 0 and 5 deg clockwise from north) at 4 m: one sphere due north,
    its centre beyond the nearest return by the radius the 15 deg width implies."""
    d = clear()
    d[[71, 0, 1]] = 400
    cfg = src.RangeConfig(inflation_m=0.0)
    r = src.range_report(obstacle_distance(d), np.array([1.0, 2.0, 3.0]), 0.0, 0.0, cfg)
    assert len(r) == 1 and r.ids[0] == -1 and np.all(np.isnan(r.velocity_enu_mps))
    s = math.sin(math.radians(5.0))  # 3 sectors: 2 increments wide
    radius = 4.0 * s / (1.0 - s)
    assert r.radius_m[0] == pytest.approx(radius)
    np.testing.assert_allclose(r.position_enu_m[0], [1.0, 2.0 + 4.0 + radius, 3.0], atol=1e-9)


def test_range_body_frame_turns_with_the_vehicle_and_offset_is_honoured():
    """Sector 0 in MAV_FRAME_BODY_FRD is the nose: a vehicle facing east (ENU yaw 0) puts
    it east, facing north (ENU yaw 90 deg) north; an angle offset of 90 deg (clockwise)
    moves it to the right."""
    d = clear()
    d[0] = 500
    cfg = src.RangeConfig(inflation_m=0.0, min_radius_m=0.3)
    east = src.range_report(obstacle_distance(d, src.MAV_FRAME_BODY_FRD), np.zeros(3), 0.0,
                            0.0, cfg)  # fmt: skip
    assert east.position_enu_m[0][0] > 5.0 and abs(east.position_enu_m[0][1]) < 1e-9
    north = src.range_report(obstacle_distance(d, src.MAV_FRAME_BODY_FRD), np.zeros(3),
                             math.pi / 2, 0.0, cfg)  # fmt: skip
    assert north.position_enu_m[0][1] > 5.0 and abs(north.position_enu_m[0][0]) < 1e-9
    right = src.range_report(obstacle_distance(d, src.MAV_FRAME_BODY_FRD, offset=90.0),
                             np.zeros(3), math.pi / 2, 0.0, cfg)  # fmt: skip
    assert right.position_enu_m[0][0] > 5.0  # facing north, the right is east


def test_range_no_data_below_min_and_separate_obstacles():
    d = clear()
    d[10] = 10  # below min_distance (20 cm): no data, not an obstacle
    d[20:23] = 300
    d[23:25] = 700  # a jump of 4 m: another obstacle behind
    d[40] = src.UINT16_MAX
    r = src.range_report(obstacle_distance(d), np.zeros(3), 0.0, 0.0, src.RangeConfig())
    assert len(r) == 2
    dist = np.linalg.norm(r.position_enu_m, axis=1)
    assert sorted(np.round(dist - r.radius_m, 6)) == [3.0, 7.0]


def test_range_a_wall_is_cut_into_spheres_and_increment_f_wins():
    d = clear()
    d[:36] = 200  # half a circle at 2 m
    r = src.range_report(obstacle_distance(d), np.zeros(3), 0.0, 0.0, src.RangeConfig())
    assert len(r) >= 3 and np.all(r.radius_m <= 3.0 + 0.2)
    fine = clear()
    fine[1] = 500
    r = src.range_report(obstacle_distance(fine, increment=10, increment_f=2.5), np.zeros(3),
                         0.0, 0.0, src.RangeConfig())  # fmt: skip
    bearing = math.degrees(math.atan2(r.position_enu_m[0][0], r.position_enu_m[0][1]))
    assert bearing == pytest.approx(2.5)  # clockwise from north: sector 1 of 2.5 deg


@pytest.mark.parametrize(
    ("kw", "reason"),
    [
        ({"frame": 7}, "range_bad_frame"),
        ({"increment": 0}, "range_bad_increment"),
        ({"offset": float("nan")}, "range_bad_increment"),
        ({"lo": 500, "hi": 100}, "range_bad_limits"),
        ({"hi": src.UINT16_MAX}, "range_bad_limits"),
    ],
)
def test_range_garbage_is_refused(kw, reason):
    assert src.range_report(obstacle_distance(clear(), **kw), np.zeros(3), 0.0, 0.0,
                            src.RangeConfig()) == reason  # fmt: skip


def sphere(position, radius=1.0):
    return ObstacleSpec(
        name="s",
        shape="sphere",
        semi_axes_m=np.full(3, radius),
        rotation=np.eye(3),
        position_m=np.array(position, float),
        velocity_mps=np.zeros(3),
    )


@pytest.mark.parametrize("yaw_deg", [0.0, 37.0, 90.0, -120.0])
def test_simulated_range_sensor_read_back_finds_the_sphere(yaw_deg):
    """The simulator's 72-sector scan of a 1 m sphere 6 m away, sent as OBSTACLE_DISTANCE in
    the body frame, comes back through the adapter as one sphere within 0.3 m of the truth,
    no smaller than it less the quantisation (one increment at 6 m: 0.5 m wide)."""
    world = ObstacleWorld([sphere([4.0, 4.5, 10.0])])
    me = np.array([0.0, 0.0, 10.0])
    yaw = math.radians(yaw_deg)
    scan = range_scan(world, me[None], np.array([yaw]), 0.0, np.random.default_rng(0), 10.0)
    cm = np.where(np.isfinite(scan[0]), np.round(scan[0] * 100), 1001).astype(int)
    r = src.range_report(obstacle_distance(cm, src.MAV_FRAME_BODY_FRD), me, yaw, 0.0,
                         src.RangeConfig())  # fmt: skip
    assert len(r) == 1
    assert np.linalg.norm(r.position_enu_m[0] - [4.0, 4.5, 10.0]) < 0.3
    assert 0.9 <= r.radius_m[0] < 1.6


def test_simulated_range_sensor_geometry():
    world = ObstacleWorld([sphere([0.0, 5.0, 0.0])])  # due north, 4 m to its surface
    for yaw_deg, sector in ((90.0, 0), (0.0, 54)):  # facing north; facing east: left = 270
        scan = range_scan(world, np.zeros((1, 3)), np.array([math.radians(yaw_deg)]), 0.0,
                          np.random.default_rng(0), 10.0)  # fmt: skip
        assert scan[0, sector] == pytest.approx(4.0, abs=1e-9)
        assert np.isinf(scan[0, (sector + 36) % 72])
    inside = range_scan(world, np.array([[0.0, 5.0, 0.0]]), np.zeros(1), 0.0,
                        np.random.default_rng(0), 10.0)  # fmt: skip
    assert np.all(inside == 0.0)


# ------------------------------------------------------------------- OBSTACLE_DISTANCE_3D
def od3d_frame(x, y, z, frame=src.MAV_FRAME_BODY_FRD, oid=src.UINT16_MAX, lo=0.2, hi=30.0,
               sysid=1):  # fmt: skip
    """ArduPilot's OBSTACLE_DISTANCE_3D as it arrives (packed by its own dialect)."""
    from pymavlink.dialects.v20 import ardupilotmega as apm

    enc = apm.MAVLink(None, sysid, 1)
    return bytes(enc.obstacle_distance_3d_encode(0, 0, frame, oid, x, y, z, lo, hi).pack(enc))


def test_obstacle_distance_3d_is_decoded_from_the_raw_frame_with_its_crc():
    p = src.decode_obstacle_distance_3d(od3d_frame(1.5, -2.0, 0.25, oid=7, sysid=3))
    f32 = float(np.float32(0.2))  # a float on the wire
    assert p == src.ObstaclePoint(3, src.MAV_FRAME_BODY_FRD, (1.5, -2.0, 0.25), f32, 30.0, 7)
    # a trailing-zero-trimmed payload (MAVLink 2) still unpacks
    z = src.decode_obstacle_distance_3d(od3d_frame(0.0, 0.0, 0.0, frame=0, oid=0, lo=0, hi=0))
    assert z.xyz == (0.0, 0.0, 0.0) and z.frame == 0 and z.obstacle_id == 0
    good = bytearray(od3d_frame(1.0, 2.0, 3.0))
    bad = good.copy()
    bad[14] ^= 0x01  # one bit of the payload
    assert src.decode_obstacle_distance_3d(bytes(bad)) == "range3d_bad_crc"
    assert src.decode_obstacle_distance_3d(bytes(good[:-3])) == "range3d_bad_frame"
    assert src.decode_obstacle_distance_3d(b"\xfe" + bytes(good[1:])) == "range3d_bad_frame"
    # the common dialect's pymavlink hands it on undecoded, with the raw frame
    msg = mav.MAVLink(None).parse_char(bytearray(good))
    assert msg.get_type() == f"UNKNOWN_{src.OBSTACLE_DISTANCE_3D_ID}"
    assert src.decode_obstacle_distance_3d(msg.get_msgbuf()).xyz == (1.0, 2.0, 3.0)


def test_obstacle_distance_3d_frames_and_limits():
    pose = np.array([10.0, 20.0, 5.0])
    yaw90 = np.array([math.cos(math.pi / 4), 0.0, 0.0, math.sin(math.pi / 4)])  # nose north
    ahead = src.decode_obstacle_distance_3d(od3d_frame(3.0, 1.0, -0.5))  # FRD: right, up
    np.testing.assert_allclose(src.point_enu(ahead, pose, yaw90, np.zeros(3)),
                               [11.0, 23.0, 5.5], atol=1e-12)  # fmt: skip
    origin = np.array([100.0, 0.0, 0.0])
    local = src.decode_obstacle_distance_3d(od3d_frame(23.0, -88.0, -5.0, frame=1))  # NED
    np.testing.assert_allclose(src.point_enu(local, pose, yaw90, origin), [12.0, 23.0, 5.0])
    far = src.decode_obstacle_distance_3d(od3d_frame(31.0, 0.0, 0.0))
    assert src.point_enu(far, pose, yaw90, origin) == "range3d_out_of_range"
    near = src.decode_obstacle_distance_3d(od3d_frame(0.1, 0.0, 0.0))
    assert src.point_enu(near, pose, yaw90, origin) == "range3d_out_of_range"
    other = src.decode_obstacle_distance_3d(od3d_frame(3.0, 0.0, 0.0, frame=8))
    assert src.point_enu(other, pose, yaw90, origin) == "range3d_bad_frame"
    nan = src.decode_obstacle_distance_3d(od3d_frame(float("nan"), 0.0, 0.0))
    assert src.point_enu(nan, pose, yaw90, origin) == "range3d_bad_value"


def test_obstacle_points_cluster_by_id_and_by_distance():
    cfg = src.RangeConfig(cluster_gap_m=1.0, min_radius_m=0.3, inflation_m=0.0)
    pts = np.array([
        [0.0, 0.0, 0.0], [0.8, 0.0, 0.0], [1.6, 0.0, 0.0],  # a chain 0.8 m apart: one
        [10.0, 0.0, 0.0],  # alone: the smallest sphere
        [5.0, 5.0, 0.0], [5.0, 9.0, 0.0],  # far apart, but one identified obstacle
    ])  # fmt: skip
    ids = np.array([src.UINT16_MAX] * 4 + [42, 42])
    centres, radii, tids = src.cluster_points(pts, ids, cfg)
    got = {int(t): (c, r) for t, c, r in zip(tids, centres, radii, strict=True) if t >= 0}
    c42, r42 = got[src.RANGE3D_ID_BASE + 42]
    np.testing.assert_allclose(c42, [5.0, 7.0, 0.0])
    assert r42 == pytest.approx(2.0)
    anon = sorted((float(c[0]), float(r)) for t, c, r in zip(tids, centres, radii, strict=True)
                  if t < 0)  # fmt: skip
    assert anon == [pytest.approx((0.8, 0.8)), pytest.approx((10.0, 0.3))]


def test_the_scalar_rotation_of_a_point_equals_the_rotation_matrix():
    from companion.guidance.rotations import quat_to_dcm

    rng = np.random.default_rng(4)
    for _ in range(200):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        v = rng.normal(size=3) * 10.0
        np.testing.assert_allclose(src._rotate(q, *v), quat_to_dcm(q) @ v, atol=1e-12)
