"""A swarm peer in its own process, for tests/test_bus.py (run as a script, not collected).

Prints ``OPENING``, opens a :class:`companion.bus.SwarmBus` (a client blocks there until its
router answers), declares its liveliness token, prints ``READY`` and
publishes its state at ``--rate-hz`` (send time = ``time.time()``) for ``--duration-s`` seconds,
then closes the bus. Tests end it with SIGKILL by pid.
"""

from __future__ import annotations

import argparse
import sys
import time

from companion.bus import BusConfig, SwarmBus
from companion.wire import Health, Mode, VehicleState


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser()
    p.add_argument("--swarm", required=True)
    p.add_argument("--id", type=int, required=True)
    p.add_argument("--mode", default="peer")
    p.add_argument("--listen", action="append", default=[])
    p.add_argument("--connect", action="append", default=[])
    p.add_argument("--rate-hz", type=float, default=50.0)
    p.add_argument("--duration-s", type=float, default=30.0)
    p.add_argument("--lease-ms", type=int, default=1000)
    a = p.parse_args(argv)
    cfg = BusConfig(
        swarm=a.swarm, mode=a.mode, listen=a.listen, connect=a.connect, lease_ms=a.lease_ms
    )
    print("OPENING", flush=True)
    with SwarmBus(cfg, a.id) as bus:  # client mode: blocks here until the router is up
        bus.declare_alive()
        print("READY", flush=True)
        period = 1.0 / a.rate_hz
        t_end = time.monotonic() + a.duration_s
        seq = 0
        while time.monotonic() < t_end:
            bus.publish_state(
                VehicleState(
                    vehicle_id=a.id,
                    seq=seq,
                    send_time_s=time.time(),
                    position_enu_m=(float(a.id), 0.0, 10.0),
                    velocity_enu_mps=(0.0, 0.0, 0.0),
                    mode=Mode.OFFBOARD,
                    health=Health.LINK_OK | Health.ARMED | Health.IN_AIR,
                )
            )
            seq += 1
            time.sleep(period)
    return 0


if __name__ == "__main__":
    sys.exit(main())
