"""Table 3 live with the obstacles seen through the sources real vehicles have, not the
simulator's Zenoh detections: ADS-B traffic (ADSB_VEHICLE) and a 360 degree range sensor
(OBSTACLE_DISTANCE), both on each vehicle's autopilot link. One flight: the simulator presents
both obstacles as traffic and every vehicle's range sensor; vehicles 0-3 take obstacles from
ADS-B only, vehicles 4-7 from their range sensor only (``--obstacle-sources``)."""

from __future__ import annotations

import numpy as np
import pytest
import yaml
from live_flights import FAST, events, fly, scenario

from companion.config import CONFIG_DIR

pytestmark = pytest.mark.live

ADSB, RANGE = (0, 1, 2, 3), (4, 5, 6, 7)


def surface_clearance(out) -> np.ndarray:
    """Each vehicle's smallest distance (m) from its centre to an obstacle's surface, over
    the whole flight, from the simulator's ground truth (spheres)."""
    z = np.load(out / "sim_run.npz")
    p, o = z["position_enu_m"], z["obstacle_position_enu_m"]
    d = np.linalg.norm(p[:, :, None, :] - o[:, None, :, :], axis=-1)
    return (d - z["obstacle_semi_axes_m"][None, None, :, 0]).min(axis=(0, 2))


def test_table_3_with_ads_b_traffic_and_range_sensors(tmp_path):
    raw = yaml.safe_load((CONFIG_DIR / "paper_delta_obstacles.yaml").read_text())
    obstacles = [dict(o, traffic=True) for o in raw["obstacles"]]
    sensing = dict(raw["sensing"], sources=["adsb", "range"])
    # 24 s of trajectory: the encounter is over by about 22 s (no re-forming measured here:
    # the Table 3 flight of test_live.py does that)
    path = scenario(tmp_path, "paper_delta_obstacles", mission=FAST, duration_s=24.0,
                    obstacles=obstacles, sensing=sensing)  # fmt: skip
    out = tmp_path / "run"
    per_vehicle = {k: ("--obstacle-sources", "adsb") for k in ADSB}
    per_vehicle |= {k: ("--obstacle-sources", "range") for k in RANGE}
    res, _ = fly(path, out, vehicle_args=per_vehicle)
    assert res["mission_completed"], res
    assert res["collisions"] == 0, res["collision_events"]
    for k in range(8):
        stop = [e for e in events(out, k) if e["event"] == "stop"][-1]
        mine = "adsb" if k in ADSB else "range"
        assert stop["sources"] == [mine], (k, stop["sources"])
        assert set(stop["sources_received"]) == {mine}, (k, stop)
        # ADS-B at 2 Hz per aircraft, the range sensor at the sensing rate (20 Hz)
        assert stop["sources_received"][mine] > (40 if mine == "adsb" else 500), (k, stop)
        # nothing dropped but the range reports before the vehicle's own pose was known
        assert set(stop["sources_rejected"]) <= {"range_no_pose"}, (k, stop)
        assert stop["bus_received"]["detections"] == 0  # no Zenoh detections subscribed
    clear = surface_clearance(out)
    # Both groups met the obstacles (each has a vehicle within 6 m of a surface: measured
    # 3.4 m and 0.7 m), and each kept its margin: ADS-B traffic is a 4 m protected sphere
    # around an aircraft of radius 1 m, so its vehicles stay about 3 m off the surface
    # (measured 3.4-5.9 m); the range sensor's spheres are the measured ones (0.7-4.1 m).
    assert clear[list(ADSB)].min() < 6.0 and clear[list(RANGE)].min() < 6.0, clear
    assert clear[list(ADSB)].min() > 2.0, clear
    assert clear[list(RANGE)].min() > 0.3, clear
