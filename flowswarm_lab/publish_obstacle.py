"""``flowswarm publish-obstacle``: inject a test obstacle into a running swarm by hand.

A sphere (or an ellipsoid) moving at constant velocity is published as a perception source's
detections (``flowswarm/<swarm>/perception/<id>/detections``, docs/detections.md) at
``--rate`` for ``--duration`` seconds. The batches are stamped on the swarm's clock: until a
vehicle's state is heard, this computer's Unix time (the autopilots' GPS time on real vehicles);
once states are heard, the swarm time they carry, followed at the rate it runs (a simulator at
a speed factor runs slower or faster than this computer's clock). The obstacle's own clock is
that swarm time: it is at ``--position`` when the first batch goes out.
"""

from __future__ import annotations

import argparse
import sys
import threading
import time
from collections.abc import Callable, Sequence

import numpy as np

from companion import wire
from companion.bus import BusConfig, SwarmBus

#: How long to wait for a vehicle's state (the swarm's clock) before stamping batches with this
#: computer's Unix time, s.
STATE_WAIT_S = 3.0


class SwarmClock:
    """The swarm's time, s, followed from the send stamps of the vehicles' states: a line
    fitted (rate and offset, least squares over the last ``window`` states) against this
    computer's monotonic clock; before two states, the newest stamp plus the elapsed time, and
    before any, ``fallback()`` (Unix time)."""

    def __init__(
        self,
        window: int = 50,
        monotonic: Callable[[], float] = time.monotonic,
        fallback: Callable[[], float] = time.time,
    ):
        self._pairs: list[tuple[float, float]] = []
        self._window = window
        self._monotonic, self._fallback = monotonic, fallback
        self._lock = threading.Lock()

    def observe(self, state: wire.VehicleState) -> None:
        with self._lock:
            self._pairs.append((self._monotonic(), float(state.send_time_s)))
            del self._pairs[: -self._window]

    @property
    def following(self) -> bool:
        return bool(self._pairs)

    def now(self) -> float:
        with self._lock:
            pairs = list(self._pairs)
        m = self._monotonic()
        if not pairs:
            return self._fallback()
        if len(pairs) < 2 or pairs[-1][0] - pairs[0][0] < 0.5:
            return pairs[-1][1] + (m - pairs[-1][0])
        w, t = np.array(pairs).T
        rate, offset = np.polyfit(w - w[-1], t, 1)
        # a state is stamped when made and arrives later: the upper envelope of the stamps
        # is the clock (the least-delayed sample sets the offset)
        offset += float(np.max(t - (offset + rate * (w - w[-1]))))
        return float(offset + rate * (m - w[-1]))


def obstacle_batch(
    source_id: int,
    obstacle_id: int,
    t_s: float,
    position: np.ndarray,
    semi_axes: np.ndarray,
    quat_wxyz: np.ndarray,
) -> wire.DetectionBatch:
    return wire.DetectionBatch(
        vehicle_id=source_id,
        t_s=t_s,
        ids=np.array([obstacle_id]),
        position_enu_m=np.asarray(position, float)[None],
        semi_axes_m=np.asarray(semi_axes, float)[None],
        quat_wxyz=np.asarray(quat_wxyz, float)[None],
    )


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="flowswarm publish-obstacle",
        description="Publish a test obstacle (a sphere or an ellipsoid at constant velocity, "
        "ENU metres in the swarm frame) into a running swarm over Zenoh.",
    )
    add_arguments(ap)
    return ap


def add_arguments(ap: argparse.ArgumentParser) -> None:
    ap.add_argument("--swarm", default="flowswarm", help="swarm name (Zenoh key prefix)")
    ap.add_argument(
        "--connect",
        action="append",
        default=[],
        help="Zenoh endpoint to connect to (a companion's or the simulator's; repeatable), "
        "e.g. tcp/127.0.0.1:7447",
    )
    ap.add_argument("--zenoh-mode", default="peer", choices=("peer", "client"))
    ap.add_argument("--position", type=float, nargs=3, required=True, metavar=("E", "N", "U"))
    ap.add_argument(
        "--velocity", type=float, nargs=3, default=(0.0, 0.0, 0.0), metavar=("VE", "VN", "VU")
    )
    ap.add_argument("--radius", type=float, default=1.0, help="sphere radius, m")
    ap.add_argument(
        "--semi-axes", type=float, nargs=3, metavar=("A", "B", "C"), help="ellipsoid instead"
    )
    ap.add_argument("--rate", type=float, default=20.0, help="batches per second (default 20)")
    ap.add_argument("--duration", type=float, default=30.0, help="seconds (default 30)")
    ap.add_argument("--source-id", type=int, default=0, help="perception source id (0..65534)")
    ap.add_argument("--obstacle-id", type=int, default=900, help="the obstacle's track id")


def run(args: argparse.Namespace, stop: threading.Event | None = None, log=print) -> int:
    stop = stop or threading.Event()
    axes = np.array(args.semi_axes if args.semi_axes else [args.radius] * 3, float)
    p0, v = np.array(args.position, float), np.array(args.velocity, float)
    quat = np.array([1.0, 0.0, 0.0, 0.0])
    obstacle_batch(args.source_id, args.obstacle_id, 0.0, p0, axes, quat)  # validates
    if not (0.0 < args.rate <= 100.0 and args.duration > 0.0):
        raise SystemExit("publish-obstacle: --rate in (0, 100] and --duration > 0")
    clock = SwarmClock()
    bus = SwarmBus(BusConfig(swarm=args.swarm, mode=args.zenoh_mode, connect=tuple(args.connect)))
    sent = 0
    try:
        bus.subscribe_states(clock.observe)  # the swarm's time, from its vehicles' states
        waited = time.monotonic()
        while not clock.following and time.monotonic() - waited < STATE_WAIT_S:
            stop.wait(0.05)  # a swarm is flying: take its clock, not this computer's
        t_wall0 = time.monotonic()
        period = 1.0 / args.rate
        t0 = None
        while not stop.is_set() and time.monotonic() - t_wall0 < args.duration:
            now = clock.now()
            t0 = now if t0 is None else t0
            bus.publish_detections(
                obstacle_batch(args.source_id, args.obstacle_id, now, p0 + v * (now - t0),
                               axes, quat),
                perception=True,
            )  # fmt: skip
            sent += 1
            if sent == 1 or sent % max(1, int(5 * args.rate)) == 0:
                where = "the swarm's clock" if clock.following else "this computer's clock"
                log(f"publish-obstacle: {sent} batches, at {np.round(p0 + v * (now - t0), 2)} "
                    f"m, stamped on {where}")  # fmt: skip
            stop.wait(period)
    finally:
        bus.close()
    log(f"publish-obstacle: done, {sent} batches")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    return run(build_parser().parse_args(argv), log=lambda s: print(s, file=sys.stderr))


if __name__ == "__main__":
    raise SystemExit(main())
