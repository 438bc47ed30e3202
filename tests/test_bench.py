"""``flowswarm_lab.bench``'s row builders at tiny sizes: every row gets a finite positive value.

Nothing timed is asserted (the machine is shared); only that each builder runs and fills its rows.
"""

from __future__ import annotations

import json
import math
import os

import pytest

from flowswarm_lab import bench

TINY = bench.BenchConfig(
    repeat=1,
    min_time_s=0.0,
    max_row_s=0.1,
    tick_samples=5,
    formation_sizes=(4, 40),  # 40 > DENSE_MAX_VEHICLES: the sparse VRB path too
    formation_obstacles=2,
    slot_sizes=(3, 10),
    flow_vehicles=(1, 2),
    obstacle_counts=(1, 3),
    law_vehicles=2,
    physics_sizes=(1, 2),
    physics_steps=100,
    batch_sizes=(1, 4),
    batch_duration_s=0.2,
    batch_repeat=1,
    sim_cpu_s=0.0,
    latency_s=0.5,
    stack_cpu_s=0.0,  # a live 8-vehicle flight: measured by make bench only
    mesh_cpu_s=0.5,
    mesh_n=3,
    cold_samples=3,
)


def _check(rows: list[bench.Row], n_expected: int) -> None:
    assert len(rows) == n_expected
    for r in rows:
        assert isinstance(r, bench.Row)
        assert r.name and r.size and r.unit and r.group
        assert math.isfinite(r.value) and r.value > 0.0, r
        assert r.shown() != "n/a"


def test_kernel_rows():
    _check(bench.guidance_rows(TINY), 7)
    _check(bench.wire_rows(TINY), 3)
    _check(bench.source_rows(TINY), 4)
    _check(bench.formation_rows(TINY), 2)
    vrb = bench.vrb_rows(TINY)
    _check(vrb, 2)
    assert [r.size for r in vrb] == ["N = 4 (dense)", "N = 40 (sparse)"]
    _check(bench.slot_rows(TINY), 2)
    _check(bench.flow_rows(TINY), 2 * 2 + 2)  # spheres for 1 and 2 vehicles, ellipsoids for 2


def test_law_rows_cover_every_law():
    from companion.guidance.avoidance import AVOIDANCE_LAWS

    rows = bench.law_rows(TINY)
    _check(rows, 2 * 2 * len(AVOIDANCE_LAWS))
    assert {r.name for r in rows} == {f"avoidance_field {law}" for law in AVOIDANCE_LAWS}


def test_obstacles_clear_of_vehicles():
    import numpy as np

    rng = np.random.default_rng(0)
    vehicles = bench.lattice_slots(27)
    obs = bench.obstacles_around(rng, vehicles, 50, "ellipsoid")
    assert len(obs) == 50
    d = np.linalg.norm(obs.position[:, None, :] - vehicles[None, :, :], axis=-1)
    assert d.min() >= obs.bounding_radius.max() + 1.0


def test_simulator_rows():
    _check(bench.physics_rows(TINY), 2 * 2)
    rows = bench.batch_rows(TINY)
    _check(rows, 2 * 2)
    assert {r.unit for r in rows} == {bench.UNIT_RT}


def test_zenoh_latency_rows_end_their_subprocess():
    ended: list[int] = []
    rows = bench.zenoh_latency_rows(TINY, ended=ended)
    _check(rows, 2)
    assert ended, "the publisher subprocess was not recorded as ended"
    for pid in ended:  # reaped: no such process (nor zombie) any more
        with pytest.raises(ProcessLookupError):
            os.kill(pid, 0)


def test_table_and_json(tmp_path, capsys):
    rows = [
        bench.Row("g1", "a", "N = 1", 1.5e-5, bench.UNIT_S, "< 1 ms"),
        bench.Row("g2", "b", "8 veh", 12.0, bench.UNIT_RT),
        bench.Row("g2", "c", "8 veh", float("nan"), bench.UNIT_CORE),
    ]
    bench.print_rows(rows)
    out = capsys.readouterr().out
    assert "[g1]" in out and "[g2]" in out and "15.0 us" in out and "12.0x" in out
    path = tmp_path / "bench.json"
    bench.write_json(rows, path)
    data = json.loads(path.read_text())
    assert [d["name"] for d in data] == ["a", "b", "c"]
    assert set(data[0]) >= {"name", "size", "value", "unit", "target"}
    assert data[0]["value"] == 1.5e-5 and data[2]["value"] is None


@pytest.mark.parametrize("zenoh, processes", [("peer", 3), ("router", 4)])
def test_mesh_floor_rows_end_every_process(zenoh, processes):
    ended: list[int] = []
    rows = bench.mesh_floor_rows(TINY, ended, zenoh=zenoh)
    _check(rows, 2)
    assert len(ended) == processes
    for pid in ended:  # reaped: no such process (nor zombie) any more
        with pytest.raises(ProcessLookupError):
            os.kill(pid, 0)


def test_sim_cpu_row():
    _check([bench.sim_cpu_row(bench.BenchConfig(sim_cpu_s=1.0))], 1)
