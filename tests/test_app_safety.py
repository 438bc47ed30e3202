"""The companion process against a scripted autopilot (tests/scripted_autopilot.py): who has the
vehicle, stale data, lossy links. In-process and deterministic: one manual clock drives the
autopilot, the companion's link and its swarm clock; each test flies ``Companion.tick`` by hand,
given/when/then, as PX4's unit tests do on an injected clock. No Zenoh (the bus's own checks are
in test_bus.py); the obstacle sensor's batches go in through the bus's callback."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
from scripted_autopilot import ScriptedAutopilot

from companion import frames, wire
from companion.app import Companion, CompanionConfig
from companion.authority import Authority
from companion.mission import refill_allocation
from companion.scenario import load_scenario, scenario_from_dict
from companion.shared_sensing import HOLD_BRAKE_MPS2, braking

DO_SET_MODE, NAV_TAKEOFF, NAV_LAND, ARM = 176, 22, 21, 400
#: mission time 0 comes this long after the autopilot booted (the clock syncs before)
EPOCH_AFTER_BOOT_S = 5.0
MISSION = {"takeoff_at_s": 1.0, "offboard_at_s": 6.0, "trajectory_at_s": 9.0, "land_at_s": 30.0}


class Rig:
    """A companion (vehicle 0) flying against a scripted autopilot on a shared manual clock."""

    def __init__(
        self,
        tmp_path,
        flavour="px4",
        *,
        mission=None,
        safety=None,
        sensing=None,
        epoch_after_boot_s=EPOCH_AFTER_BOOT_S,
        base="single_figure_eight",
        bus=None,
        **cfg,
    ):
        self.ap = ScriptedAutopilot(flavour, system_id=1, seed=cfg.pop("seed", 0))
        self.ap.drop_in = cfg.pop("drop_in", 0.0)
        self.ap.drop_out = cfg.pop("drop_out", 0.0)
        base = load_scenario(base)
        raw = dict(base.raw, mission=mission or MISSION, safety=safety or {})
        if sensing is not None:
            raw["sensing"] = sensing
        raw["vehicle"] = base.raw["vehicle"]
        sc = scenario_from_dict(raw, path=base.path)
        if "setpoint_mode" in cfg:
            sp = dataclasses.replace(sc.setpoints, mode=cfg.pop("setpoint_mode"))
            sc = dataclasses.replace(sc, setpoints=sp)
        self.sc = sc
        self.out = tmp_path
        self.epoch = ScriptedAutopilot.UNIX_AT_BOOT_S + epoch_after_boot_s
        self.comp = Companion(
            CompanionConfig(
                scenario=sc,
                vehicle_id=0,
                fc=self.ap.connection,
                epoch_s=self.epoch,
                bus=bus,
                out_dir=tmp_path,
                clock=self.ap.clock,
                **cfg,
            )
        )
        self.link = self.comp.link
        assert self.ap.handshake(self.link)
        self.comp.prepare()
        assert self.ap.pump(self.link, 10.0, until=lambda: self.comp.clock.synced)
        self.tick_s = self.comp.tick_s

    def fly(self, seconds: float, until=None, each=None) -> bool:
        """Tick the companion for up to ``seconds`` of clock time (the autopilot steps between
        ticks); stop early once ``until()`` holds (returns whether it did)."""
        for _ in range(round(seconds / self.tick_s)):
            self.ap.step(self.tick_s)
            if each is not None:
                each()
            self.comp.tick()
            if until is not None and until():
                return True
        return until is None

    def fly_to(self, tau_s: float, **kw) -> None:
        self.fly(tau_s - self.comp.tau(), **kw)

    def events(self, kind: str | None = None) -> list[dict]:
        self.comp._events.flush()
        lines = (self.out / "vehicle_0.events.jsonl").read_text().splitlines()
        evs = [json.loads(x) for x in lines]
        return [e for e in evs if kind is None or e["event"] == kind]

    def commands(self, cmd: int, first_only: bool = True) -> list:
        """The autopilot's received commands with that id (first transmissions only)."""
        return [
            c
            for c in self.ap.commands
            if c.command == cmd and (c.confirmation == 0 or not first_only)
        ]

    def engaged(self) -> None:
        """Given: the vehicle took off and flies the trajectory under guidance."""
        self.fly_to(MISSION["trajectory_at_s"] + 1.0)
        assert self.comp.authority.state is Authority.ENGAGED
        assert self.ap.mode == ("OFFBOARD" if self.ap.flavour == "px4" else "GUIDED")

    def close(self) -> None:
        self.comp.close()
        self.ap.close()


@pytest.fixture
def rig(tmp_path, request):
    rigs = []

    def make(*args, **kw):
        r = Rig(tmp_path / f"r{len(rigs)}", *args, **kw)
        rigs.append(r)
        return r

    yield make
    for r in rigs:
        r.close()


HOLD = {"px4": "AUTO.LOITER", "ardupilot": "LOITER"}
OURS = {"px4": "OFFBOARD", "ardupilot": "GUIDED"}
LAND = {"px4": "AUTO.LAND", "ardupilot": "LAND"}


@pytest.mark.parametrize("flavour", ["px4", "ardupilot"])
def test_a_pilot_switch_to_hold_is_left_alone_until_handed_back(rig, flavour):
    r = rig(flavour)
    r.engaged()
    # when the pilot (RC or GCS) selects Hold mid-mission
    r.ap.pilot_set_mode(HOLD[flavour])
    n_mode = len(r.commands(DO_SET_MODE))
    r.fly(5.0)
    # then the vehicle stays in Hold: no mode request, and the pilot's GCS is told why
    assert r.ap.mode == HOLD[flavour]
    assert len(r.commands(DO_SET_MODE)) == n_mode
    assert r.comp.authority.state is Authority.YIELDED
    assert any("yielded to " + HOLD[flavour] in t for t in r.ap.statustexts)
    [ev] = r.events("authority_yielded")
    assert ev["from"] == "engaged"
    # when the pilot hands back (selects OFFBOARD/GUIDED again)
    here = r.ap.position_enu_m.copy()
    n_sp = len(r.ap.setpoints)
    r.ap.pilot_set_mode(OURS[flavour])
    r.fly(0.2)
    # then guidance resumes from where the vehicle is: the first setpoints start at it
    assert r.comp.authority.state is Authority.ENGAGED
    assert any("handed back" in t for t in r.ap.statustexts)
    first = r.ap.setpoints[n_sp]
    sp_enu = np.array([first.y, first.x, -first.z])
    assert np.linalg.norm(sp_enu - here) < 0.6  # the shaper's leash, not the slot 10 m away


@pytest.mark.parametrize("flavour", ["px4", "ardupilot"])
def test_a_vehicle_landed_by_the_gcs_stays_on_the_ground(rig, flavour):
    r = rig(flavour)
    r.engaged()
    n_arm = len(r.commands(ARM))
    # when the GCS lands it mid-mission and it disarms on the ground
    r.ap.pilot_set_mode(LAND[flavour])
    assert r.fly(20.0, until=lambda: not r.ap.armed)
    # then the companion never arms it again, to the end of the mission
    r.fly_to(MISSION["land_at_s"] + 5.0)
    assert not r.ap.armed and r.ap.on_ground
    assert len(r.commands(ARM)) == n_arm
    assert len(r.commands(NAV_TAKEOFF)) == 1  # the one of the take-off window
    assert r.comp.authority.state is Authority.GROUNDED
    assert r.commands(NAV_LAND) == []  # yielded: no LAND of its own either


def test_px4_takes_off_to_the_scenario_altitude(rig):
    r = rig("px4", mission=MISSION | {"takeoff_altitude_m": 4.0})
    r.fly_to(MISSION["offboard_at_s"] - 0.5)
    assert r.ap.param("MIS_TAKEOFF_ALT") == pytest.approx(4.0)
    assert r.ap.position_enu_m[2] == pytest.approx(4.0, abs=0.05)


def test_the_land_phase_sends_land_until_acknowledged_once(rig):
    r = rig("px4")
    r.engaged()
    r.ap.unanswered_commands.add(NAV_LAND)  # the first LANDs are lost
    r.fly_to(MISSION["land_at_s"] + 1.0)
    assert r.ap.mode == "OFFBOARD" and len(r.commands(NAV_LAND, first_only=False)) >= 2
    r.ap.unanswered_commands.discard(NAV_LAND)
    assert r.fly(30.0, until=lambda: r.comp.done)
    assert not r.ap.armed
    # one LAND command: retransmitted under the command protocol until its ACK, then no more
    assert len(r.commands(NAV_LAND)) == 1
    assert [e["result"] for e in r.events("land_ack")] == [0]


def test_no_land_command_when_yielded_in_the_land_phase(rig):
    r = rig("px4")
    r.engaged()
    r.ap.pilot_set_mode("AUTO.LOITER")
    r.fly_to(MISSION["land_at_s"] + 5.0)
    assert r.commands(NAV_LAND) == [] and r.ap.mode == "AUTO.LOITER"


def test_engaging_gives_up_when_the_mode_never_comes(rig):
    r = rig("px4", safety={"engage_attempts": 3, "engage_retry_s": 1.0})
    r.ap.unanswered_commands.add(DO_SET_MODE)
    # each request is retried under the command protocol (6 tries, 0.5 s apart) before the next
    assert r.fly(30.0, until=lambda: r.comp.authority.state is Authority.GAVE_UP)
    assert len(r.commands(DO_SET_MODE)) == 3
    n = len(r.ap.commands)
    r.fly(5.0)
    assert any("gave up" in t for t in r.ap.statustexts)
    assert all(c.command != DO_SET_MODE for c in r.ap.commands[n:])


def test_a_late_start_does_not_take_off(rig):
    r = rig("px4", epoch_after_boot_s=-10.0)  # mission time 10 s at start: form-up
    r.fly(3.0)  # the vehicle on the ground
    assert r.comp.authority.state is Authority.GROUNDED
    assert r.commands(ARM) == [] and not r.ap.armed


def test_frozen_telemetry_stops_the_setpoints_and_the_failsafe_has_the_last_word(rig):
    r = rig("px4")
    r.engaged()
    # when LOCAL_POSITION_NED stops while heartbeats go on
    r.ap.freeze_telemetry(True)
    n_sp = len(r.ap.setpoints)
    r.fly(0.5)
    # then the setpoints stop within the state-age bound (0.2 s) plus a tick
    assert len(r.ap.setpoints) - n_sp <= round(0.22 / r.tick_s) + 1
    assert r.events("state_stale")
    # and the autopilot's offboard-loss failsafe takes over (COM_OF_LOSS_T): latched yielded
    assert r.fly(3.0, until=lambda: r.ap.mode == "AUTO.LOITER")
    assert r.fly(1.5, until=lambda: r.comp.authority.state is Authority.YIELDED)
    # when the telemetry comes back, the companion does not take the vehicle back
    r.ap.freeze_telemetry(False)
    r.fly(3.0)
    assert r.events("state_fresh") and r.ap.mode == "AUTO.LOITER"


def test_stale_telemetry_resumes_by_itself_while_still_in_offboard(rig):
    r = rig("px4")
    r.engaged()
    r.ap.freeze_telemetry(True)
    r.fly(0.4)  # shorter than COM_OF_LOSS_T: still in OFFBOARD
    r.ap.freeze_telemetry(False)
    n_sp = len(r.ap.setpoints)
    r.fly(1.0)
    assert r.ap.mode == "OFFBOARD" and r.comp.authority.guiding
    assert len(r.ap.setpoints) - n_sp >= round(0.9 / r.tick_s)


def test_a_lost_link_commands_nothing_and_the_failsafe_keeps_the_vehicle(rig):
    r = rig("px4")
    r.engaged()
    r.ap.silence(True)
    n_cmd = len(r.ap.commands)
    r.fly(5.0)
    assert r.events("link_lost")
    r.ap.silence(False)
    r.fly(3.0)
    # the failsafe took the vehicle while the link was down: it stays the pilot's
    assert r.ap.mode == "AUTO.LOITER" and r.comp.authority.state is Authority.YIELDED
    assert all(c.command != DO_SET_MODE for c in r.ap.commands[n_cmd:])


@pytest.mark.parametrize("loss", [0.05, 0.20])
def test_a_whole_mission_over_a_lossy_link(rig, loss):
    """5 % and 20 % of the datagrams lost both ways (seeded): take-off, engagement and landing
    still happen, every stream request is applied and every command callback fires once."""
    r = rig("px4", seed=3, drop_in=loss, drop_out=loss)
    r.fly_to(MISSION["trajectory_at_s"] + 1.0)
    assert r.comp.authority.state is Authority.ENGAGED
    requested = {m for m, _ in r.ap.interval_requests}
    assert {32, 2, 31, 245} <= requested
    assert r.fly(40.0, until=lambda: r.comp.done)
    assert not r.ap.armed
    assert r.link.callback_errors == 0
    acks = [e["event"] for e in r.events() if e["event"].endswith("_ack")]
    assert acks.count("land_ack") == 1 and acks.count("arm_ack") == 1


def test_sensor_loss_holds_where_the_vehicle_is_and_resumes(rig):
    r = rig("px4", sensor_watch=True)

    def heartbeat():  # the simulator's sensor: an empty batch every tick
        if beating:
            t = r.comp.swarm_now()
            r.comp._on_detections(
                wire.DetectionBatch(0, t, [], np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((0, 4)))
            )

    beating = True
    r.fly_to(MISSION["trajectory_at_s"] + 1.0, each=heartbeat)
    assert r.comp.authority.guiding and not r.comp._sensor_lost
    beating = False
    at_loss: dict = {}

    def lost() -> bool:  # the state the companion held on: the one of the tick that lost it
        if r.comp._sensor_lost and not at_loss:
            st = r.comp.link.state
            at_loss.update(p=st.position_m.copy(), v=st.velocity_mps.copy())
        return bool(at_loss)

    assert r.fly(1.0, until=lost, each=heartbeat)
    r.fly(1.0, each=heartbeat)
    assert r.events("sensor_lost") and any("sensor lost: hold" in t for t in r.ap.statustexts)
    held = r.ap.setpoints[-1]
    # it braked (at HOLD_BRAKE_MPS2 along its path, as PX4's Hold) to a stop and holds there,
    # not where it was: a position step there would overshoot and fly back
    p, v = at_loss["p"], at_loss["v"]
    assert np.linalg.norm(v) > 0.5  # it was flying the figure-eight
    stop = p + v * np.linalg.norm(v) / (2.0 * HOLD_BRAKE_MPS2)
    held_enu = frames.ned_to_enu(np.array([held.x, held.y, held.z])) + r.comp.link._offset()
    np.testing.assert_allclose(held_enu, stop, atol=1e-3)
    assert (held.vx, held.vy, held.vz) == (0.0, 0.0, 0.0)
    r.fly(1.0, each=heartbeat)
    last = r.ap.setpoints[-1]
    assert (last.x, last.y, last.z) == (held.x, held.y, held.z)  # one fixed position
    beating = True
    r.fly(0.5, each=heartbeat)
    assert r.events("sensor_back")
    assert (r.ap.setpoints[-1].x, r.ap.setpoints[-1].y) != (held.x, held.y)


def test_braking_is_a_constant_deceleration_to_the_stopping_point():
    p0, v0, a = np.array([1.0, 2.0, 5.0]), np.array([1.2, -0.9, 0.0]), 3.0
    speed = np.linalg.norm(v0)
    p, v, acc = braking(p0, v0, 0.0, a)
    assert np.allclose(p, p0) and np.allclose(v, v0)
    assert np.allclose(acc, -a * v0 / speed)  # along the path, backwards
    half = speed / a / 2
    p, v, _ = braking(p0, v0, half, a)
    assert np.allclose(v, v0 / 2) and np.allclose(p, p0 + v0 * half * 0.75)
    stop = p0 + v0 * speed / (2 * a)
    for t in (speed / a, 10.0):
        p, v, acc = braking(p0, v0, t, a)
        assert np.allclose(p, stop) and np.allclose(v, 0.0) and np.allclose(acc, 0.0)
    p, v, acc = braking(p0, np.zeros(3), 0.0, a)  # standing still: holds where it is
    assert np.allclose(p, p0) and np.allclose(v, 0.0) and np.allclose(acc, 0.0)


def test_ardupilot_attitude_thrust_sets_guid_options_first(rig):
    r = rig("ardupilot", setpoint_mode="attitude_thrust")
    r.fly(1.0)
    assert r.ap.param("GUID_OPTIONS") & 8
    assert [e["thrust_is_thrust"] for e in r.events("guid_options")] == [True]


def test_a_restarted_companion_keeps_the_latch(rig, tmp_path):
    r = rig("px4")
    r.engaged()
    r.ap.pilot_set_mode("AUTO.LOITER")
    r.fly(0.5)
    saved = json.loads((r.out / "vehicle_0.authority.json").read_text())
    assert saved["state"] == "yielded"
    r.comp.close()
    # a new process of the same mission, same output folder: still hands off
    r.comp = Companion(dataclasses.replace(r.comp.cfg))
    r.link = r.comp.link
    assert r.comp.authority.state is Authority.YIELDED
    assert r.ap.handshake(r.link)
    r.comp.prepare()
    assert r.ap.pump(r.link, 10.0, until=lambda: r.comp.clock.synced)
    n = len(r.ap.commands)
    r.fly(5.0)
    assert all(c.command != DO_SET_MODE for c in r.ap.commands[n:])
    assert r.ap.mode == "AUTO.LOITER"


def test_the_takeoff_point_is_latched_on_the_ground_once_and_kept_by_a_restart(rig):
    # given a companion on the ground before the take-off window
    r = rig("px4")
    r.fly(0.5)
    ground = r.ap.position_enu_m.copy()
    # then it has latched where the vehicle stands, once, for the whole flight
    [ev] = r.events("takeoff_point")
    np.testing.assert_allclose(ev["position_enu_m"], ground, atol=0.01)
    r.engaged()
    r.fly(1.0)
    assert len(r.events("takeoff_point")) == 1
    # and, flying without a swarm bus, allocates no slots: vehicle 0 flies slot 0
    assert not r.events("slots") and r.comp.slots.slot_of is None
    assert r.comp.membership.slot_of == (0,)
    # and a restarted process of the same mission keeps the point
    point = r.comp.slots.point
    r.comp.close()
    r.comp = Companion(dataclasses.replace(r.comp.cfg))
    assert r.comp.slots.point == point


def test_a_saved_allocation_of_another_formation_is_not_flown(rig, tmp_path):
    # given a slots file of this mission saved for an eight-slot formation
    out = tmp_path / "r0"
    out.mkdir()
    epoch = ScriptedAutopilot.UNIX_AT_BOOT_S + EPOCH_AFTER_BOOT_S
    saved = {"mission": epoch, "point": [epoch + 1.0, 0.0, 0.0, 0.0], "slot_of": list(range(8))}
    (out / "vehicle_0.slots.json").write_text(json.dumps(saved))
    # when a one-vehicle companion starts there, then it starts, without that allocation
    r = rig("px4")
    assert r.comp.slots.slot_of is None and r.comp.membership.slot_of == (0,)
    assert r.comp.slots.point is not None  # (its take-off point is its own, kept)
    r.engaged()


def _batch(r: Rig, ids, positions, radius_m: float) -> wire.DetectionBatch:
    n = len(ids)
    return wire.DetectionBatch(
        0,
        r.comp.swarm_now(),
        ids,
        positions,
        np.full((n, 3), radius_m),
        np.tile([1.0, 0.0, 0.0, 0.0], (n, 1)),
    )


def test_a_claimed_1_km_obstacle_is_rejected_and_the_flight_goes_on(rig):
    r = rig("px4")
    r.engaged()
    near = r.ap.position_enu_m + [3.0, 0.0, 0.0]
    r.fly(0.2, each=lambda: r.comp._on_detections(_batch(r, [5], [near], 1000.0)))
    assert r.comp.counters.rejected.get("detection_oversized", 0) >= 5
    assert len(r.comp.tracker) == 0 and r.comp.authority.guiding
    # a real one next to it is tracked
    r.fly(0.2, each=lambda: r.comp._on_detections(_batch(r, [6], [near], 1.0)))
    assert len(r.comp.tracker) == 1


def test_ten_thousand_anonymous_detections_in_one_tick_are_bounded(rig):
    r = rig("px4")
    r.engaged()
    rng = np.random.default_rng(0)
    here = r.ap.position_enu_m

    def flood():
        for _ in range(10):  # 10 batches of 1,000 (a batch holds at most 1,024)
            pts = here + rng.uniform([-9, -9, -2], [9, 9, 2], size=(1000, 3))
            r.comp._on_detections(_batch(r, [-1] * 1000, pts, 0.5))

    n_sp = len(r.ap.setpoints)
    r.fly(0.1, each=flood)
    tracker = r.comp.tracker
    assert len(tracker) <= tracker.config.max_anonymous_tracks
    assert tracker.rejected["overflow"] + tracker.rejected["track_limit"] > 0
    assert len(r.ap.setpoints) > n_sp and r.comp.authority.guiding  # still flying


class FakeSwarm:
    """The swarm as vehicle 0's bus hears it (in place of :class:`companion.bus.SwarmBus`):
    the peers the test puts in ``air`` (alive, in the air, at their slots around the formation
    reference) or ``ground`` (alive, landed), stamped now; a peer in neither is silent."""

    def __init__(self, cfg, vehicle_id, *, clock, **_):
        self.clock = clock
        self.air: set[int] = set()
        self.ground: set[int] = set()
        self.where = None  # vid -> position now (set by the test)
        self.rejected, self.received, self.detections_cpu_s = {}, {}, 0.0

    def subscribe_states(self, *a, **k) -> None: ...
    def subscribe_liveliness(self, *a, **k) -> None: ...
    def subscribe_takeoffs(self, *a, **k) -> None: ...
    def subscribe_detections(self, *a, **k) -> None: ...
    def declare_alive(self, *a, **k) -> None: ...
    def publish_state_values(self, **k) -> None: ...
    def publish_takeoff(self, point) -> None: ...
    def publish_detections(self, batch, perception=False) -> None: ...
    def close(self) -> None: ...

    def poll(self) -> int:
        return 0

    def takeoff_points(self) -> dict:
        return {}

    def alive_peers(self) -> set[int]:
        return self.air | self.ground

    def peers_snapshot(self) -> dict[int, wire.VehicleState]:
        now, air = self.clock(), int(wire.Health.IN_AIR | wire.Health.POSITION_OK)
        return {
            v: wire.VehicleState(v, 1, now, tuple(self.where(v)), (0.0, 0.0, 0.0),
                                 health=air if v in self.air else 0)  # fmt: skip
            for v in self.air | self.ground
        }


def test_slots_are_refilled_over_the_members_and_kept_for_a_vehicle_maybe_still_there(
    rig, monkeypatch
):
    """Slots re-allocated in the air (companion.mission.refill_allocation): from the
    trajectory's start, when members leave or come back; a vehicle last heard in the air keeps
    its slot, one heard on the ground gives it up."""
    import companion.app
    from companion.bus import BusConfig
    from companion.guidance.reference import vehicle_references
    from companion.mission import formation_reference

    monkeypatch.setattr(companion.app, "SwarmBus", FakeSwarm)
    # (obstacles from ADS-B: a source that is no sensor the swarm must hear a heartbeat of)
    adsb = {"noise_std_m": 0.05, "rate_hz": 20.0, "kalman_filter": True, "sources": ["adsb"]}
    r = rig("px4", base="paper_delta_obstacles", bus=BusConfig(swarm="t"), sensing=adsb)
    comp, swarm = r.comp, r.comp.bus

    def where(v: int) -> np.ndarray:
        ref = formation_reference(comp.trajectory, comp.timeline, comp.tau())
        return vehicle_references(ref, comp.sc.slots_local_m)[0][comp.membership.formup[v]]

    swarm.where, swarm.air = where, set(range(1, 8))
    formup = tuple(range(8))  # (only its own take-off point heard: it leads, the rest in order)
    # given the delta forming up: vehicle 2 lands, and nothing is re-allocated before the
    # trajectory (vehicles join one by one then)
    r.fly_to(MISSION["offboard_at_s"] + 1.0)
    assert comp.membership.formup == formup
    swarm.air.discard(2), swarm.ground.add(2)
    r.fly_to(MISSION["trajectory_at_s"] - 0.5)
    assert comp.membership.slot_of == formup and not r.events("slots_reallocated")
    # when the trajectory starts: the slots over the seven, vehicle 2's taken up by a chain
    r.fly_to(MISSION["trajectory_at_s"] + 0.5)
    [ev] = r.events("slots_reallocated")
    want = refill_allocation(formup, (0, 1, 3, 4, 5, 6, 7), frozenset(), comp.sc.slots_local_m,
                             comp.sc.slot_priority)  # fmt: skip
    assert tuple(ev["slot_of"]) == want == comp.membership.slot_of and ev["kept"] == []
    assert sorted(want[v] for v in ev["members"]) == list(range(7))
    assert any("flowswarm: slot 0 of 8 (7 members, 0 kept)" in t for t in r.ap.statustexts)
    # when vehicle 1 goes silent (last heard in the air: it may hover in its slot): it keeps
    # its slot, nobody moves
    swarm.air.discard(1)
    r.fly(1.0)
    assert len(r.events("slots_reallocated")) == 1 and comp.membership.slot_of == want
    assert r.events("formation")[-1]["members"] == [0, 3, 4, 5, 6, 7]
    # when it is heard again, on the ground: its slot is filled
    swarm.ground.add(1)
    r.fly(1.0)
    ev = r.events("slots_reallocated")[-1]
    assert ev["members"] == [0, 3, 4, 5, 6, 7] and ev["kept"] == []
    assert sorted(ev["slot_of"][v] for v in ev["members"]) == [0, 1, 2, 3, 4, 5]
    # then both back in the air: the form-up slots again
    swarm.air |= {1, 2}
    swarm.ground.clear()
    r.fly(1.0)
    assert r.events("slots_reallocated")[-1]["slot_of"] == list(formup)
    assert comp.membership.slot_of == formup
