"""Records that survive faults (companion.records): atomic files, per-tick records in chunks."""

from __future__ import annotations

import numpy as np
import pytest

from companion import records
from companion.records import TickRecorder, read_ticks, write_atomic


class Clock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


def test_write_atomic_replaces_whole_and_leaves_no_temporary(tmp_path):
    target = tmp_path / "results.json"
    target.write_text("old")
    write_atomic(target, '{"new": 1}\n')
    assert target.read_text() == '{"new": 1}\n'
    write_atomic(target, b"\x00\x01")
    assert target.read_bytes() == b"\x00\x01"
    assert [p.name for p in tmp_path.iterdir()] == ["results.json"]


def test_a_killed_recorder_loses_at_most_one_chunk_and_a_restart_appends(tmp_path):
    clock = Clock()
    stem = tmp_path / "vehicle_0"
    rec = TickRecorder(stem, chunk_s=10.0, clock=clock)
    # given 25 s of ticks at 50 Hz, and the process killed (no flush at the end)
    for k in range(1250):
        clock.t += 0.02
        rec["tau"].append(k * 0.02)
        rec["position"].append(np.array([k, 0.0, 1.0]))
        rec.maybe_flush()
    saved = read_ticks(stem)
    # then at least the first 15 s are on disk, whole, in order
    assert saved["tau"].size >= 750 and saved["position"].shape == (saved["tau"].size, 3)
    assert np.all(np.diff(saved["tau"]) > 0)
    assert 1250 - saved["tau"].size <= 500  # at most the last 10 s lost
    # when a new process of the same vehicle records more, nothing is overwritten
    rec2 = TickRecorder(stem, chunk_s=10.0, clock=clock)
    rec2["tau"].append(1000.0)
    rec2.flush()
    again = read_ticks(stem)
    assert again["tau"].size == saved["tau"].size + 1 and again["tau"][-1] == 1000.0
    assert not list(tmp_path.rglob(".*.tmp"))


def test_read_ticks_of_nothing_is_empty(tmp_path):
    assert read_ticks(tmp_path / "vehicle_9") == {}
    TickRecorder(tmp_path / "vehicle_9").flush()  # nothing recorded: no file
    assert list(tmp_path.rglob("*.npz")) == []


def test_a_new_run_clears_the_previous_runs_records_and_nothing_else(tmp_path):
    from flowswarm_lab.launcher import clear_run

    for name in ("vehicle_0.events.jsonl", "vehicle_0.tlog", "sim.log", "results.json", "mine.txt"):
        (tmp_path / name).write_text("x")
    rec = TickRecorder(tmp_path / "vehicle_0")
    rec["tau"].append(1.0)
    rec.flush()
    clear_run(tmp_path)
    assert [p.name for p in tmp_path.iterdir()] == ["mine.txt"]


def test_sampled_cpu_counts_a_random_sixteenth_of_the_runs_sixteen_times(monkeypatch):
    # given a section that costs exactly 1 ms of thread CPU time per run (a scripted clock)
    clock = iter(x * 1e-3 for x in range(10**6))
    monkeypatch.setattr(records.time, "thread_time", lambda: next(clock))
    meter = records.SampledCpu(every=16, seed=3)
    for _ in range(8000):
        with meter:
            pass
    # then the estimate is the 8 s it cost, within the sampling error (500 runs timed)
    assert 8.0 * 0.85 < meter.seconds < 8.0 * 1.15
    # and the clock was read for about one run in sixteen only
    assert next(clock) < 2 * 8000 / 16 * 1.2
    # and a meter that times every run is exact
    every = records.SampledCpu(every=1)
    for _ in range(10):
        with every:
            pass
    assert every.seconds == pytest.approx(10 * 1e-3)
