"""The swarm clock (companion.clock.AutopilotClock) on an injected monotonic clock: the
autopilot's time followed at any speed, through receive delays, restarts and missing Unix time."""

from __future__ import annotations

import math

import numpy as np
import pytest

from companion.clock import AutopilotClock


class FakeMono:
    def __init__(self) -> None:
        self.t = 1000.0

    def __call__(self) -> float:
        return self.t


def _feed(clock, mono, speed, seconds, rate_hz=50.0, delay_s=None, boot0=5.0, unix0=1.7e9):
    """Stream LOCAL_POSITION_NED stamps (and SYSTEM_TIME at 1 Hz) from an autopilot whose time
    runs at ``speed`` x the local clock; ``delay_s(k)`` the receive delay of sample k."""
    n = int(seconds * rate_hz)
    start = mono.t
    for k in range(n):
        sent = start + k / rate_hz  # local instant the autopilot sent it
        boot = boot0 + (sent - start) * speed
        mono.t = sent + (delay_s(k) if delay_s else 0.0)
        clock.observe_boot(boot)
        if k % int(rate_hz) == 0:
            clock.observe_unix(unix0 + boot, boot)
    mono.t = start + n / rate_hz
    return boot0 + (mono.t - start) * speed  # the autopilot's boot time now


@pytest.mark.parametrize("speed", [1.0, 0.5, 0.25, 2.0])
def test_given_an_autopilot_at_any_speed_when_streaming_then_now_follows_it(speed):
    mono = FakeMono()
    clock = AutopilotClock(mono)
    boot_now = _feed(clock, mono, speed, 6.0)
    assert clock.synced and clock.unix_source == "autopilot"
    assert clock.rate == pytest.approx(speed, rel=1e-6)
    assert clock.now() == pytest.approx(1.7e9 + boot_now, abs=1e-6)
    # the instant a future swarm time is reached, on the local clock
    target = 1.7e9 + boot_now + 1.0
    assert clock.monotonic_at(target) == pytest.approx(mono.t + 1.0 / speed, abs=1e-6)


def test_given_receive_delays_when_fitted_then_the_least_delayed_samples_win():
    """Delays only ever make a sample late: the lower envelope is the autopilot's time.
    Jittery delays up to 30 ms with some at 0 (measured on the loaded 2-core machine: a tick
    drains what queued since the last one, up to one 20 ms tick plus scheduling)."""
    mono = FakeMono()
    clock = AutopilotClock(mono)
    rng = np.random.default_rng(1)
    delays = rng.uniform(0.0, 0.03, 400)
    delays[::25] = 0.0
    boot_now = _feed(clock, mono, 0.5, 8.0, delay_s=lambda k: delays[k])
    assert clock.rate == pytest.approx(0.5, rel=0.01)
    assert abs(clock.now() - (1.7e9 + boot_now)) < 0.005  # a quarter of a 20 ms tick


def test_given_a_late_sample_then_now_never_goes_back():
    mono = FakeMono()
    clock = AutopilotClock(mono)
    _feed(clock, mono, 1.0, 2.0)
    t1 = clock.now()
    clock.observe_boot(5.0 + 2.0 - 0.5)  # a stale, reordered stamp
    assert clock.now() >= t1


def test_given_no_unix_time_when_fallback_then_local_wall_clock_gives_the_offset():
    mono = FakeMono()
    clock = AutopilotClock(mono)
    for k in range(60):
        mono.t += 0.02
        clock.observe_boot(3.0 + 0.02 * k)
        assert not clock.observe_unix(0.0, 3.0 + 0.02 * k)  # an autopilot without GPS time
    assert not clock.synced and clock.has_samples
    clock.use_local_unix(wall_s=1.8e9)
    assert clock.synced and clock.unix_source == "local"
    assert clock.now() == pytest.approx(1.8e9, abs=1e-9)


def test_given_an_autopilot_restart_then_the_fit_starts_afresh():
    mono = FakeMono()
    clock = AutopilotClock(mono)
    _feed(clock, mono, 0.5, 4.0, boot0=100.0)
    assert clock.rate == pytest.approx(0.5)
    _feed(clock, mono, 1.0, 4.0, boot0=0.0, unix0=1.9e9)  # rebooted: boot time back to 0
    assert clock.restarts == 1
    assert clock.rate == pytest.approx(1.0, rel=1e-6)
    assert clock.now() == pytest.approx(1.9e9 + 4.0, abs=1e-6)


def test_given_garbage_stamps_then_they_are_ignored():
    mono = FakeMono()
    clock = AutopilotClock(mono)
    clock.observe_boot(math.nan)
    clock.observe_boot(math.inf)
    assert not clock.has_samples
    assert not clock.observe_unix(math.nan, 1.0)
    with pytest.raises(RuntimeError):
        clock.now()


def test_given_a_slow_autopilot_then_the_clock_is_not_synced_before_its_rate_is_fitted():
    """At speed 0.05 the first samples say nothing about the rate: a clock synced on them (rate
    1) would run 20 times fast, and the companion would take off before its time."""
    mono = FakeMono()
    clock = AutopilotClock(mono)
    _feed(clock, mono, 0.05, 6.0)  # 0.3 s of autopilot time, SYSTEM_TIME included
    assert clock.unix_offset_s is not None and not clock.synced
    _feed(clock, mono, 0.05, 6.0, boot0=5.3)  # 0.6 s in all
    assert clock.synced and clock.rate == pytest.approx(0.05, rel=1e-3)
