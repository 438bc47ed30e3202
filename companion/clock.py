"""Swarm time: the autopilot's clock, as the companion sees it from its telemetry (no I/O).

Every companion of a swarm keeps mission time on its *autopilot's* clock, not on the computer it
runs on. On a real vehicle the autopilot's Unix time comes from GPS (PX4 and ArduPilot set their
real-time clock from the receiver), so the companions of a swarm agree on it without NTP; in
simulation it is the simulator's simulated time, which may run at any speed
(``flowswarm-sim --speed X``, like ``PX4_SIM_SPEED_FACTOR``) and pauses when the simulator
stalls. The companion follows either without knowing which.

Two kinds of samples come from the MAVLink link:

* ``time_boot_ms`` of every streamed state message (LOCAL_POSITION_NED at 50 Hz), received at a
  local monotonic instant: :meth:`AutopilotClock.observe_boot`. From these the clock fits how fast
  the autopilot's time runs against the local monotonic clock (the *rate*: 1 on a real vehicle,
  the speed factor in simulation) and anchors itself on the least-delayed sample of the last few
  seconds (receive delays only ever make a sample look late, so the lower envelope is the truth);
* SYSTEM_TIME's ``(time_unix_usec, time_boot_ms)`` pair: :meth:`AutopilotClock.observe_unix`,
  the offset from boot time to Unix time. An autopilot without a time source reports
  ``time_unix_usec = 0``; :meth:`AutopilotClock.use_local_unix` then takes the offset from the
  companion's own wall clock (which must then be synchronised across the swarm, e.g. by NTP).

:meth:`AutopilotClock.now` is the swarm time (Unix s) at this instant, never decreasing;
:meth:`AutopilotClock.monotonic_at` is the local monotonic instant at which the swarm time will
reach a given value (what the tick loop sleeps to). A reboot or restart of the autopilot (its
boot time going back) starts the fit afresh.
"""

from __future__ import annotations

import collections
import math
import time
from collections.abc import Callable

#: Samples are reduced to the least-delayed one per bin of this many local seconds.
BIN_S = 0.1
#: The rate is fitted over this much autopilot time (s) of binned samples, at most MAX_BINS of
#: them (at speed 0.05, 300 bins of 0.1 s hold 1.5 s of autopilot time).
WINDOW_S = 5.0
MAX_BINS = 300
#: The rate is fitted once this much autopilot time (s) has been observed; not synced before.
MIN_FIT_SPAN_S = 0.5
#: A boot time this far (s) behind the last one is an autopilot restart: the fit starts afresh.
RESTART_JUMP_S = 1.0
#: Rates outside these bounds are not believed (they are clamped).
RATE_MIN, RATE_MAX = 0.01, 100.0


class AutopilotClock:
    """The autopilot's clock estimated from telemetry stamps; see the module docstring.

    ``monotonic``: the local clock (injectable for tests), s.
    """

    def __init__(self, monotonic: Callable[[], float] = time.monotonic) -> None:
        self._mono = monotonic
        self.rate = 1.0
        self.unix_offset_s: float | None = None  # Unix time - boot time, s
        self.unix_source = ""  # "autopilot" or "local" once known
        self.restarts = 0
        self.fitted = False  # the rate has been fitted over MIN_FIT_SPAN_S at least once
        self._bins: collections.deque[tuple[float, float]] = collections.deque()
        self._bin: tuple[float, float] | None = None  # (mono, boot) best of the open bin
        self._bin_start = -math.inf
        self._anchor: tuple[float, float] | None = None  # (mono, boot)
        self._last_boot = -math.inf
        self._last_now = -math.inf
        self._now_restarts = 0

    # --- samples ----------------------------------------------------------------------------
    def observe_boot(self, boot_s: float, rx_mono_s: float | None = None) -> None:
        """A telemetry stamp: the autopilot's boot time ``boot_s`` (s) of a message received at
        local monotonic ``rx_mono_s`` (default now). Non-finite stamps are ignored."""
        mono = self._mono() if rx_mono_s is None else float(rx_mono_s)
        boot = float(boot_s)
        if not (math.isfinite(boot) and math.isfinite(mono)):
            return
        if boot < self._last_boot - RESTART_JUMP_S:
            self._restart()
        self._last_boot = max(self._last_boot, boot)
        if self._anchor is None or self._delay(mono, boot) < self._delay(*self._anchor):
            self._anchor = (mono, boot)
        if mono - self._bin_start >= BIN_S:
            if self._bin is not None:
                self._bins.append(self._bin)
                self._refit(mono)
            self._bin, self._bin_start = (mono, boot), mono
        elif self._bin is None or self._delay(mono, boot) < self._delay(*self._bin):
            self._bin = (mono, boot)

    def observe_unix(self, unix_s: float, boot_s: float) -> bool:
        """SYSTEM_TIME: the autopilot's Unix time ``unix_s`` at its boot time ``boot_s``. Returns
        False (and changes nothing) when the autopilot has no Unix time (0) or it is not
        finite."""
        if not (math.isfinite(unix_s) and math.isfinite(boot_s)) or unix_s <= 0.0:
            return False
        self.unix_offset_s = float(unix_s) - float(boot_s)
        self.unix_source = "autopilot"
        return True

    def use_local_unix(self, wall_s: float | None = None) -> None:
        """Take the Unix offset from the local wall clock (an autopilot without a time source)."""
        if self._anchor is None:
            return
        wall = time.time() if wall_s is None else float(wall_s)
        self.unix_offset_s = wall - self.boot_now()
        self.unix_source = "local"

    def _restart(self) -> None:
        self.restarts += 1
        self._bins.clear()
        self._bin, self._bin_start, self._anchor = None, -math.inf, None
        self._last_boot = -math.inf
        self.rate = 1.0
        self.fitted = False

    def _delay(self, mono: float, boot: float) -> float:
        """How late a sample arrived, up to a constant: smaller is closer to the truth."""
        return mono - boot / self.rate

    def _refit(self, mono_now: float) -> None:
        while self._bins and (
            len(self._bins) > MAX_BINS or self._last_boot - self._bins[0][1] > WINDOW_S
        ):
            self._bins.popleft()
        pts = list(self._bins)
        if self._bin is not None:
            pts.append(self._bin)
        if len(pts) >= 3 and pts[-1][1] - pts[0][1] >= MIN_FIT_SPAN_S:
            m0, b0 = pts[0]
            xs = [m - m0 for m, _ in pts]
            ys = [b - b0 for _, b in pts]
            mx, my = sum(xs) / len(xs), sum(ys) / len(ys)
            sxx = sum((x - mx) ** 2 for x in xs)
            if sxx > 0.0:
                slope = sum((x - mx) * (y - my) for x, y in zip(xs, ys, strict=True)) / sxx
                self.rate = min(max(slope, RATE_MIN), RATE_MAX)
                self.fitted = True
        # the least-delayed sample of the window under the (new) rate
        self._anchor = min(pts, key=lambda p: self._delay(*p)) if pts else self._anchor

    # --- reading ----------------------------------------------------------------------------
    @property
    def synced(self) -> bool:
        """True once the rate is fitted (over :data:`MIN_FIT_SPAN_S` of the autopilot's time: a
        simulator at speed 0.05 would otherwise look 20 times fast until then) and the Unix
        offset is known."""
        return self.fitted and self._anchor is not None and self.unix_offset_s is not None

    @property
    def has_samples(self) -> bool:
        return self._anchor is not None

    @property
    def latest_boot_s(self) -> float:
        """The newest telemetry stamp observed (the autopilot's boot time, s; -inf before)."""
        return self._last_boot

    def boot_now(self, mono_s: float | None = None) -> float:
        """The autopilot's boot time (s) at local monotonic ``mono_s`` (default now)."""
        if self._anchor is None:
            raise RuntimeError("no telemetry stamp observed yet")
        mono = self._mono() if mono_s is None else float(mono_s)
        a_mono, a_boot = self._anchor
        return a_boot + (mono - a_mono) * self.rate

    def boot_to_swarm(self, boot_s: float) -> float:
        """Swarm time (Unix s) of the autopilot's boot time ``boot_s``."""
        if self.unix_offset_s is None:
            raise RuntimeError("the autopilot's Unix time is not known yet")
        return float(boot_s) + self.unix_offset_s

    def now(self) -> float:
        """Swarm time (Unix s) now; never decreases between calls (barring a restart)."""
        t = self.boot_to_swarm(self.boot_now())
        if t < self._last_now and self.restarts == self._now_restarts:
            return self._last_now
        self._last_now, self._now_restarts = t, self.restarts
        return t

    def monotonic_at(self, swarm_s: float) -> float:
        """The local monotonic instant (s) at which the swarm time reaches ``swarm_s``."""
        if self._anchor is None or self.unix_offset_s is None:
            raise RuntimeError("clock not synchronised yet")
        a_mono, a_boot = self._anchor
        return a_mono + (float(swarm_s) - self.unix_offset_s - a_boot) / self.rate
