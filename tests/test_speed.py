"""The launcher's speed factor and clock (flowswarm_lab.launcher) and the companions' state rate
(companion.app.state_rate_hz): no processes are started.

:func:`choose_speed` is tested on a made-up machine (``busy_cores``, ``machine_factor`` and the
core count monkeypatched); :class:`Launch` is built on a scenario copy in ``tmp_path`` and fed a
``sim.log`` written by the test.
"""

from __future__ import annotations

import math
import os
import re
import shutil
import sys
import types

import pytest

from companion.app import STATE_RATE_HZ, state_rate_hz
from companion.scenario import CONFIG_DIR, scenario_from_dict
from flowswarm_lab import launcher
from flowswarm_lab.launcher import (
    AUTO_SPEED_BUDGET,
    SPEED_STEPS,
    Launch,
    SpeedChoice,
    busy_cores,
    choose_speed,
    estimated_cores,
)

# ==========================================================================================
# choose_speed
# ==========================================================================================
#: A fixed cost model (the module's constants at commit a3598eb), so that the concrete speeds
#: below do not move when the measured costs are retuned; the rule tests use the live ones.
PINNED_COSTS = {
    "COMPANION_CORES": 0.12,
    "COMPANION_CORES_PER_PEER": 0.01,
    "SIM_CORES": 0.05,
    "SIM_CORES_PER_VEHICLE": 0.02,
}


@pytest.fixture
def machine(monkeypatch):
    """``set(cores=2, busy=0.0, factor=1.0, pinned=True)``: the machine choose_speed sees
    (and, with ``pinned``, the :data:`PINNED_COSTS` cost model)."""

    def set_(cores: int = 2, busy: float = 0.0, factor: float = 1.0, pinned: bool = True) -> None:
        monkeypatch.setattr(os, "sched_getaffinity", lambda _pid: set(range(cores)), raising=False)
        monkeypatch.setattr(os, "cpu_count", lambda: cores)
        monkeypatch.setattr(launcher, "busy_cores", lambda *a, **k: busy)
        monkeypatch.setattr(launcher, "machine_factor", lambda *a, **k: factor)
        if pinned:
            for name, value in PINNED_COSTS.items():
                monkeypatch.setattr(launcher, name, value)

    return set_


def expected_speed(n: int, free: float, factor: float = 1.0) -> float:
    """The rule, restated: the largest step whose estimated load fits the budget."""
    need = estimated_cores(n) * factor
    fits = [s for s in SPEED_STEPS if s * need <= AUTO_SPEED_BUDGET * free * (1 + 1e-12)]
    return max(fits) if fits else SPEED_STEPS[-1]


def test_idle_two_core_machine_flies_eight_vehicles_at_half_speed(machine):
    # given: an idle 2-core machine as fast as the reference one (pinned cost model)
    machine(cores=2, busy=0.0, factor=1.0)
    # when: choosing the speed for 8 vehicles
    choice = choose_speed(8)
    # then: half speed (the budget is 50 % of 2 free cores against 1.73 cores at real time:
    # ideal 0.578, rounded down to a step)
    assert isinstance(choice, SpeedChoice)
    need = estimated_cores(8)
    assert need == pytest.approx(1.73)
    assert AUTO_SPEED_BUDGET * 2.0 / need == pytest.approx(0.578, abs=1e-3)
    assert choice.speed == 0.5
    # and the reason names the numbers it was chosen from
    why = choice.why
    assert "8 companions" in why
    assert "1.73 cores" in why
    assert "machine factor 1.00" in why
    assert "2 cores" in why and "2.0 free" in why and "0.00 busy" in why
    assert "50%" in why


def test_a_busy_machine_flies_slower(machine):
    # given: the same machine with one core kept busy by other work
    machine(cores=2, busy=1.0, factor=1.0)
    busy = choose_speed(8)
    # then: slower than when idle (0.5 x 1 free / 1.73 = 0.289 -> 0.25), and it says why
    assert busy.speed == 0.25 < 0.5
    assert "1.0 free (1.00 busy)" in busy.why
    # and a slower machine (factor 2: twice the CPU per tick) slower still
    machine(cores=2, busy=1.0, factor=2.0)
    slow = choose_speed(8)
    assert slow.speed < busy.speed
    assert "machine factor 2.00" in slow.why and f"{2 * estimated_cores(8):.2f} cores" in slow.why


def test_one_vehicle_flies_at_real_time(machine):
    # given: an idle 2-core machine
    machine(cores=2, busy=0.0, factor=1.0)
    # then: one vehicle (0.19 cores) is far within budget: real time, never faster
    choice = choose_speed(1)
    assert choice.speed == 1.0 == SPEED_STEPS[0]
    assert "1 companions" in choice.why


@pytest.mark.parametrize(
    ("cores", "busy", "factor", "n"),
    [(2, 2.0, 4.0, 8), (2, 5.0, 100.0, 32), (1, 1.0, 4.0, 64), (2, 1.9, 1.0, 32)],
)
def test_never_below_the_slowest_step(machine, cores, busy, factor, n):
    # given: a machine with no free core (or worse) and a slow clock
    machine(cores=cores, busy=busy, factor=factor)
    # then: the slowest step, and the free cores and factor are clamped (0.5, at most 4)
    choice = choose_speed(n)
    assert choice.speed == SPEED_STEPS[-1]
    if busy >= cores:
        assert "0.5 free" in choice.why
    if factor > 4.0:
        assert "machine factor 4.00" in choice.why


@pytest.mark.parametrize("busy", [0.0, 0.3, 0.7, 1.0, 1.4, 1.8])
@pytest.mark.parametrize("n", [1, 2, 4, 8, 16, 32])
def test_speed_is_a_step_within_budget_and_falls_with_load(machine, n, busy):
    # given: a 2-core reference machine with some of it busy (the module's own cost model)
    machine(cores=2, busy=busy, factor=1.0, pinned=False)
    choice = choose_speed(n)
    # then: a step, the largest whose estimated load fits the budget (or the slowest)
    assert choice.speed in SPEED_STEPS
    assert choice.speed == expected_speed(n, max(2.0 - busy, 0.5))
    assert f"{estimated_cores(n):.2f} cores" in choice.why
    # and more load never speeds it up
    machine(cores=2, busy=busy + 0.2, factor=1.0, pinned=False)
    assert choose_speed(n).speed <= choice.speed


def test_speed_steps_descend():
    assert list(SPEED_STEPS) == sorted(SPEED_STEPS, reverse=True)
    assert SPEED_STEPS[0] == 1.0 and SPEED_STEPS[-1] > 0


def test_estimated_cores_grows_with_the_swarm(machine):
    # the module's cost model, then the pinned one
    for pinned in (False, True):
        machine(pinned=pinned)
        need = [estimated_cores(n) for n in range(1, 65)]
        assert all(b > a for a, b in zip(need, need[1:], strict=False))
        # one vehicle: one companion without peers and the simulator of one
        one = launcher.COMPANION_CORES + launcher.SIM_CORES + launcher.SIM_CORES_PER_VEHICLE
        assert estimated_cores(1) == pytest.approx(one)
    assert estimated_cores(1) == pytest.approx(0.19)  # pinned: 0.12 + 0.05 + 0.02


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc/stat")
def test_busy_cores_is_between_zero_and_the_core_count():
    # when: measuring for 0.2 s on this (Linux) machine
    busy = busy_cores(0.2)
    # then: a number of cores, not more than there are
    assert math.isfinite(busy)
    assert 0.0 <= busy <= (os.cpu_count() or 1) + 1e-9


def test_busy_cores_falls_back_to_the_load_average(monkeypatch):
    # given: no /proc/stat
    def no_proc_stat():
        raise OSError("no /proc/stat")

    monkeypatch.setattr(launcher, "_cpu_times", no_proc_stat)
    monkeypatch.setattr(os, "getloadavg", lambda: (1.25, 1.0, 0.5), raising=False)
    # then: the 1-minute load average, without waiting
    assert busy_cores(5.0) == 1.25


# ==========================================================================================
# Launch: the simulator's clock start, mission time
# ==========================================================================================
@pytest.fixture
def launch(tmp_path):
    """A Launch on a copy of the 1-vehicle figure-eight scenario, no process started. What
    start() would have set is set here: the launch time, the epoch (launch + margin), the clock
    start (not yet known) and a stand-in for the simulator process (clock_started() reads the
    log only once the simulator exists)."""
    scenario = tmp_path / "tiny.yaml"
    shutil.copy(CONFIG_DIR / "single_figure_eight.yaml", scenario)
    shutil.copytree(CONFIG_DIR / "vehicles", tmp_path / "vehicles")  # its vehicle: beside it
    la = Launch(scenario, tmp_path / "out", speed=0.5, companion_args=("--no-guidance",))
    la._t_launch = 1_700_000_000.0
    la.epoch = la._t_launch + la.startup_margin_s
    la._clock_start_wall = None
    la.procs.sim = object()
    return la


def test_launch_is_built_without_starting_anything(launch, tmp_path):
    assert launch.n == 1 and launch.speed == 0.5
    assert launch.out.is_dir() and not (launch.out / "sim.log").exists()
    assert launch.startup_margin_s == launcher.CLOCK_MARGIN_S
    assert launch.companion_args(0)[-1] == "--no-guidance"  # appended to every companion's
    assert launch.procs.companions == {}


@pytest.mark.parametrize("speed", [0.0, -1.0, 10.5, math.nan, math.inf])
def test_launch_rejects_a_bad_speed(tmp_path, speed):
    with pytest.raises(ValueError, match="speed"):
        Launch(CONFIG_DIR / "single_figure_eight.yaml", tmp_path, speed=speed)


def test_clock_started_reads_the_simulator_log(launch, monkeypatch):
    log = launch.out / "sim.log"
    monkeypatch.setattr(launcher, "time", types.SimpleNamespace(time=lambda: 1_700_000_010.0))
    # given: no log yet -> not started, mission time -inf
    assert launch.clock_started() is None
    assert launch.tau() == -math.inf
    # given: the simulator is up and waiting for its companions
    log.write_text(
        "[sim] vehicle 1: sysid 1 comp 1 px4 | api -> 127.0.0.1:14540 (local 40000)\n"
        "[sim] running: 1 vehicle(s), px4, speed 0.5, chunk 8 ms, zenoh on\n"
    )
    assert launch.clock_started() is None
    assert launch.tau() == -math.inf
    # when: it says it started its clock (run()'s line)
    with log.open("a") as f:
        f.write("[sim] clock started at wall 1700000006.250 (clients 1/1)\n")
        f.write("[sim] t=    0.00s | 1:HOLD-\n")
    # then: that wall time, and mission time from it at the launch's speed:
    # tau = (launch - epoch) + (now - clock start) * speed = -3 + 3.75 * 0.5
    assert launch.clock_started() == 1_700_000_006.25
    assert launch.tau() == pytest.approx(-3.0 + 3.75 * 0.5)
    # and the clock start is read once (a later line does not move it)
    with log.open("a") as f:
        f.write("[sim] clock started at wall 1700000099.000 (clients 1/1)\n")
    assert launch.clock_started() == 1_700_000_006.25


def test_tau_follows_the_speed(launch, monkeypatch):
    now = [1_700_000_020.0]
    monkeypatch.setattr(launcher, "time", types.SimpleNamespace(time=lambda: now[0]))
    (launch.out / "sim.log").write_text(
        "[sim] clock started at wall 1700000010.000 (clients 1/1)\n"
    )
    launch.speed = 2.0
    assert launch.tau() == pytest.approx(-3.0 + 10.0 * 2.0)
    now[0] += 1.0  # one wall second: two seconds of mission time
    assert launch.tau() == pytest.approx(-3.0 + 11.0 * 2.0)


def test_the_clock_line_format_matches(launch):
    # the line SimServer.run prints (sim_bridge/server.py) against the launcher's pattern
    line = f"[sim] clock started at wall {1712345678.9012345:.3f} (clients 8/8)"
    m = re.search(r"\[sim\] clock started at wall ([0-9.]+)", line)
    assert m and float(m.group(1)) == 1712345678.901
    (launch.out / "sim.log").write_text(line + "\n")
    assert launch.clock_started() == 1712345678.901


def test_before_start_the_clock_has_not_started(tmp_path):
    la = Launch(CONFIG_DIR / "single_figure_eight.yaml", tmp_path)
    assert la.clock_started() is None
    assert la.tau() == -math.inf


# ==========================================================================================
# state_rate_hz
# ==========================================================================================
def scenario(swarm: dict | None = None, period_s: float | None = None):
    d: dict = {
        "vehicles": {"initial_positions_m": [[0.0, 0.0, 5.0]]},
        "trajectory": {"kind": "line", "start_m": [0, 0, 5], "velocity_mps": [1, 0, 0]},
    }
    if swarm is not None:
        d["swarm"] = swarm
    if period_s is not None:
        d["setpoints"] = {"period_s": period_s}
    return scenario_from_dict(d)


def test_state_rate_default_scenario_key_and_override():
    # default: STATE_RATE_HZ (5 Hz) at the default 50 Hz tick
    assert STATE_RATE_HZ == 5.0
    assert state_rate_hz(scenario()) == STATE_RATE_HZ
    assert state_rate_hz(scenario(swarm={})) == STATE_RATE_HZ
    # the scenario's swarm.state_rate_hz
    assert state_rate_hz(scenario(swarm={"state_rate_hz": 12.5})) == 12.5
    # an override wins over both
    assert state_rate_hz(scenario(swarm={"state_rate_hz": 12.5}), 20.0) == 20.0
    assert state_rate_hz(scenario(), 2.0) == 2.0
    # at most the tick rate, which is allowed
    assert state_rate_hz(scenario(), 50.0) == 50.0
    assert state_rate_hz(scenario(period_s=0.05), 20.0) == 20.0


@pytest.mark.parametrize("bad", [0.0, -5.0, math.nan, math.inf, 50.5, 1000.0])
def test_state_rate_rejects_rates_outside_zero_to_the_tick_rate(bad):
    with pytest.raises(ValueError, match="state_rate_hz"):
        state_rate_hz(scenario(), bad)
    with pytest.raises(ValueError, match="state_rate_hz"):
        state_rate_hz(scenario(swarm={"state_rate_hz": bad}))


def test_state_rate_above_a_slower_tick_rate_is_rejected():
    # a 20 Hz tick (period 0.05 s): 25 Hz is more than one state per tick
    with pytest.raises(ValueError, match=r"\(0, 20\] Hz"):
        state_rate_hz(scenario(period_s=0.05), 25.0)
    with pytest.raises(ValueError, match=r"\(0, 20\] Hz"):
        state_rate_hz(scenario(swarm={"state_rate_hz": 25.0}, period_s=0.05))
