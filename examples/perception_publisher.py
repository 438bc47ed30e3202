"""A perception program's side of docs/detections.md, with nothing of flowswarm: Zenoh and
``struct`` only, as a program in another language would do it.

It publishes one sphere of radius 1 m circling the point (0, 10, 20) m of the swarm frame at
20 Hz, as perception source 7, stamped with this computer's Unix time (on real vehicles, the
autopilots' GPS time; against the built-in simulator, use ``flowswarm publish-obstacle``, which
follows the simulator's clock)::

    python examples/perception_publisher.py --connect tcp/127.0.0.1:7447 --seconds 30
"""

from __future__ import annotations

import argparse
import json
import math
import struct
import time

import zenoh

HEADER = struct.Struct("<BBHHHd")  # magic, version, source, count, reserved, t_s
RECORD = struct.Struct("<3di3f4f")  # centre, id, semi-axes, quaternion w x y z
MAGIC, VERSION = 0x44, 1


def batch(source: int, t_s: float, obstacles: list[tuple]) -> bytes:
    """``obstacles``: (centre (3,), id, semi-axes (3,), quaternion (4,)) each."""
    out = [HEADER.pack(MAGIC, VERSION, source, len(obstacles), 0, t_s)]
    for centre, oid, axes, quat in obstacles:
        out.append(RECORD.pack(*centre, oid, *axes, *quat))
    return b"".join(out)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--swarm", default="flowswarm")
    ap.add_argument("--connect", action="append", default=[], help="e.g. tcp/127.0.0.1:7447")
    ap.add_argument("--source", type=int, default=7)
    ap.add_argument("--seconds", type=float, default=30.0)
    args = ap.parse_args()
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps("peer"))
    conf.insert_json5("connect/endpoints", json.dumps(args.connect))
    conf.insert_json5("scouting/multicast/enabled", "false")
    key = f"flowswarm/{args.swarm}/perception/{args.source}/detections"
    with zenoh.open(conf) as session:
        pub = session.declare_publisher(key)
        t0 = time.time()
        while (now := time.time()) - t0 < args.seconds:
            a = 0.2 * (now - t0)  # rad: 0.2 rad/s around a circle of 5 m
            centre = (5.0 * math.cos(a), 10.0 + 5.0 * math.sin(a), 20.0)
            pub.put(batch(args.source, now, [(centre, 1, (1.0, 1.0, 1.0), (1.0, 0, 0, 0))]))
            time.sleep(0.05)


if __name__ == "__main__":
    main()
