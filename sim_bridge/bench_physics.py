"""Benchmark: multiple of real time of the simulator's physics + flight stack at 1 kHz.

``bench_physics(n_vehicles=8)`` flies ``n_vehicles`` vehicles through a busy mix of setpoints
(position, velocity, attitude, body rates, ground idle) and times the compiled kernel only
(:func:`sim_bridge.flight_stack.step_many`, called with ``steps_per_call`` steps per call, as
the simulator's 50 Hz loop does with 20). The first call, which loads or compiles the numba
kernel, is timed separately and not counted.

Run ``python -m sim_bridge.bench_physics`` for a table over 1, 8 and 64 vehicles.
"""

from __future__ import annotations

import time

import numpy as np

from companion.config import load_vehicle
from sim_bridge.dynamics import quat_from_euler
from sim_bridge.flight_stack import ControllerSetpoint, Swarm, step_many


def _busy_swarm(n_vehicles: int, dt_s: float) -> Swarm:
    vp = load_vehicle()
    pos = np.column_stack([np.arange(n_vehicles) * 3.0, np.zeros(n_vehicles),
                           np.full(n_vehicles, 5.0)])
    sw = Swarm(vp, n=n_vehicles, positions_enu_m=pos, dt_s=dt_s)
    sw.state.motor_speed[:] = sw.models[0].hover_motor_speed_radps
    sw.state.landed[:] = False
    h = sw.models[0].hover_thrust_norm
    kinds = [
        lambda p: ControllerSetpoint.trajectory(position_enu_m=p + [4.0, 2.0, 1.0], yaw_rad=0.5),
        lambda p: ControllerSetpoint.trajectory(velocity_enu_mps=[2.0, -1.0, 0.3]),
        lambda p: ControllerSetpoint.attitude(quat_from_euler(0.1, -0.1, 0.2), h * 1.02),
        lambda p: ControllerSetpoint.body_rates([0.05, -0.05, 0.1], h),
        lambda p: ControllerSetpoint.trajectory(position_enu_m=p, velocity_enu_mps=[0.5, 0, 0],
                                                yaw_rate_radps=0.3),
    ]
    for i in range(n_vehicles):
        sw.setpoints.set(i, kinds[i % len(kinds)](pos[i]))
    return sw


def bench_physics(
    n_vehicles: int = 8, steps: int = 20_000, steps_per_call: int = 20, dt_s: float = 0.001,
    repeats: int = 3,
) -> dict:
    """Time ``steps`` kernel steps for ``n_vehicles`` vehicles (best of ``repeats``).

    Returns a dict: ``n_vehicles``, ``rate_hz``, ``steps``, ``steps_per_call``,
    ``us_per_step`` (whole swarm), ``us_per_vehicle_step``, ``realtime_factor``
    (simulated seconds per wall second), ``first_call_s`` (numba load or compile).
    """
    sw = _busy_swarm(n_vehicles, dt_s)
    t0 = time.perf_counter()
    step_many(sw, sw.setpoints, dt_s, 1)
    first_call_s = time.perf_counter() - t0
    calls = max(1, steps // steps_per_call)
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(calls):
            step_many(sw, sw.setpoints, dt_s, steps_per_call)
        best = min(best, time.perf_counter() - t0)
    n_done = calls * steps_per_call
    us_per_step = best / n_done * 1e6
    return {
        "n_vehicles": n_vehicles,
        "rate_hz": 1.0 / dt_s,
        "steps": n_done,
        "steps_per_call": steps_per_call,
        "us_per_step": us_per_step,
        "us_per_vehicle_step": us_per_step / n_vehicles,
        "realtime_factor": n_done * dt_s / best,
        "first_call_s": first_call_s,
    }


def bench_rows(sizes: tuple[int, ...] = (1, 8, 64), steps: int = 10_000) -> list[dict]:
    """Rows for ``flowswarm_lab.bench``'s table, as dicts ``name, size, value, unit, target``: for
    each size, one kernel step (all vehicles) at 1 kHz (``value`` in seconds) and the multiple of
    real time (need >= 100x for 8 vehicles). ``steps`` kernel steps up to 8 vehicles, a fifth of
    them above."""
    rows = []
    for n in sizes:
        r = bench_physics(n, steps=steps if n <= 8 else max(steps // 5, 20))
        size = f"{n} vehicle" + ("s" if n != 1 else "")
        rows.append({"name": "sim physics+flight stack 1 kHz step", "size": size,
                     "value": r["us_per_step"] * 1e-6, "unit": "s", "target": ""})
        rows.append({"name": "sim physics+flight stack speed", "size": size,
                     "value": r["realtime_factor"], "unit": "x real time",
                     "target": ">= 100x" if n == 8 else ""})
    return rows


def main() -> None:
    print(f"{'vehicles':>8} {'us/step':>9} {'us/veh-step':>12} {'x real time':>12}")
    for n in (1, 8, 64):
        r = bench_physics(n, steps=20_000 if n <= 8 else 5_000)
        print(f"{n:>8} {r['us_per_step']:>9.2f} {r['us_per_vehicle_step']:>12.3f} "
              f"{r['realtime_factor']:>12.1f}")


if __name__ == "__main__":
    main()
