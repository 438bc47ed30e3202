"""``flowswarm-companion`` / ``python -m companion``: the companion's command line (the process
itself is :class:`companion.app.Companion`)."""

from __future__ import annotations

import argparse
import dataclasses
import logging
import os
import signal
import sys
import time
from pathlib import Path

from companion.acl import add_security_arguments, security_kwargs
from companion.app import STATE_RATE_HZ, Companion, CompanionConfig
from companion.bus import BusConfig
from companion.guidance.setpoints import SETPOINT_MODES
from companion.mavsign import read_key
from companion.scenario import load_scenario, with_sources


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="flowswarm-companion",
        description="The companion process: one per vehicle (python -m companion).",
    )
    ap.add_argument("--config", required=True, help="scenario file (configs/<scenario>.yaml)")
    ap.add_argument("--id", type=int, required=True, help="vehicle id, 0-based (sysid = id + 1)")
    ap.add_argument(
        "--fc",
        help="flight controller connection (pymavlink/MAVProxy syntax; default "
        "udpin:127.0.0.1:<14540 + id>, where the simulator and PX4 SITL send)",
    )
    ap.add_argument("--baud", type=int, default=57600, help="serial baud rate")
    ap.add_argument(
        "--epoch",
        type=float,
        help="swarm time (the autopilot's Unix time, s) of mission time 0 (default: this "
        "computer's clock now)",
    )
    ap.add_argument("--swarm", default="flowswarm", help="swarm name (Zenoh key prefix)")
    ap.add_argument("--zenoh-mode", default="peer", choices=("peer", "client"))
    ap.add_argument("--zenoh-listen", action="append", default=[], help="endpoint to listen on")
    ap.add_argument("--zenoh-connect", action="append", default=[], help="endpoint to connect to")
    add_security_arguments(ap)
    ap.add_argument("--no-zenoh", action="store_true", help="fly alone, without the swarm bus")
    ap.add_argument(
        "--state-rate",
        type=float,
        metavar="HZ",
        help=f"how often the state goes to the peers (default: the scenario's swarm."
        f"state_rate_hz, else {STATE_RATE_HZ:g}); peers are extrapolated in between",
    )
    ap.add_argument(
        "--no-guidance",
        action="store_true",
        help="I/O only (streams, Zenoh traffic, a position hold instead of the law): the CPU "
        "floor make bench measures a companion against",
    )
    ap.add_argument(
        "--mavlink-signing-key",
        metavar="FILE",
        help="MAVLink 2 signing on the autopilot link: sign what is sent, drop what the "
        "autopilot sends unsigned or signed otherwise (32 bytes or 64 hex digits; make one "
        "with: python -m companion.mavsign FILE)",
    )
    ap.add_argument(
        "--obstacle-sources",
        metavar="LIST",
        help="where obstacles come from, comma-separated: zenoh (the swarm bus's detections), "
        "adsb (ADSB_VEHICLE traffic), range (OBSTACLE_DISTANCE), range3d (ArduPilot's "
        "OBSTACLE_DISTANCE_3D); default: the scenario's sensing.sources, else zenoh",
    )
    ap.add_argument(
        "--setpoint-mode",
        choices=SETPOINT_MODES,
        help="override the scenario's setpoints.mode (default: the scenario's)",
    )
    ap.add_argument(
        "--home",
        default="47.397742,8.545594,488.0",
        help="LAT,LON,ALT of the swarm frame's origin (the simulator's --home)",
    )
    ap.add_argument("--out", default="runs/companion", help="folder for logs and records")
    ap.add_argument("-v", "--verbose", action="store_true")
    return ap


def _signing_key(path: str | None) -> bytes | None:
    if path is None:
        return None
    try:
        return read_key(path)
    except (OSError, ValueError) as exc:
        raise SystemExit(f"flowswarm-companion: {exc}") from exc


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(
        level=logging.INFO if args.verbose else logging.WARNING,
        format="%(asctime)s %(name)s %(levelname)s %(message)s",
        stream=sys.stderr,
    )
    sc = load_scenario(args.config)
    if args.obstacle_sources is not None:
        sc = with_sources(sc, args.obstacle_sources)
    if args.setpoint_mode is not None:
        sc = dataclasses.replace(
            sc, setpoints=dataclasses.replace(sc.setpoints, mode=args.setpoint_mode)
        )
    bus = None
    if not args.no_zenoh:
        try:
            bus = BusConfig(
                swarm=args.swarm,
                mode=args.zenoh_mode,
                listen=tuple(args.zenoh_listen),
                connect=tuple(args.zenoh_connect),
                **security_kwargs(args, args.swarm, sc.n_vehicles),
            )
        except ValueError as exc:
            raise SystemExit(f"flowswarm-companion: {exc}") from exc
    cfg = CompanionConfig(
        scenario=sc,
        vehicle_id=args.id,
        fc=args.fc or f"udpin:127.0.0.1:{14540 + args.id}",
        epoch_s=args.epoch if args.epoch is not None else time.time(),
        bus=bus,
        out_dir=Path(args.out),
        baud=args.baud,
        guidance=not args.no_guidance,
        state_rate_hz=args.state_rate,
        home=tuple(float(x) for x in args.home.split(",")),
        signing_key=_signing_key(args.mavlink_signing_key),
    )
    comp = Companion(cfg)
    signal.signal(signal.SIGTERM, lambda *_: comp.stop())
    signal.signal(signal.SIGINT, lambda *_: comp.stop())
    if os.environ.get("FLOWSWARM_PROFILE"):  # developer aid: a cProfile dump per companion
        import cProfile

        prof = cProfile.Profile(time.process_time)  # CPU time, not wall time
        try:
            return prof.runcall(comp.run)
        finally:
            prof.dump_stats(str(cfg.out_dir / f"vehicle_{cfg.vehicle_id}.prof"))
    return comp.run()


if __name__ == "__main__":
    raise SystemExit(main())
