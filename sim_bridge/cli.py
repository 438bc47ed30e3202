"""The simulator's command line (``flowswarm-sim``, ``python -m sim_bridge``): the options, the
:class:`~sim_bridge.server.ServerConfig` made from them, and the process that runs a
:class:`~sim_bridge.server.SimServer` until a signal or ``--duration``."""

from __future__ import annotations

import argparse
import logging
import signal
import sys
import threading
from collections.abc import Sequence
from pathlib import Path

from companion import frames
from companion.acl import add_security_arguments, security_kwargs
from companion.mavsign import read_key
from companion.scenario import load_scenario, with_sources
from sim_bridge.params import ParamError
from sim_bridge.server import (
    DEFAULT_HOME,
    DetectionPublisher,
    ServerConfig,
    SimServer,
    ZenohDetectionPublisher,
)

log = logging.getLogger("sim_bridge")


def _home(text: str) -> tuple[float, float, float]:
    try:
        lat, lon, alt = (float(v) for v in text.split(","))
        frames.MapProjection(lat, lon, alt)  # validates the ranges
    except ValueError as exc:
        raise argparse.ArgumentTypeError(
            f"--home wants LAT,LON,ALT (deg, deg, m AMSL), got {text!r}"
        ) from exc
    return lat, lon, alt


def _param(text: str) -> tuple[str, float]:
    name, sep, value = text.partition("=")
    try:
        if not sep:
            raise ValueError
        return name.strip(), float(value)
    except ValueError:
        raise argparse.ArgumentTypeError("wants NAME=VALUE") from None


def _add_scenario_arguments(ap: argparse.ArgumentParser) -> None:
    """The scenario, the number of vehicles and the autopilot they imitate."""
    ap.add_argument(
        "--config",
        help="scenario file (configs/<scenario>.yaml or a bare name); "
        "without it: --vehicles vehicles in a row, no obstacles",
    )
    ap.add_argument(
        "--vehicles",
        type=int,
        default=None,
        help="number of vehicles (default: the scenario's, else 1)",
    )
    ap.add_argument("--autopilot", choices=("px4", "ardupilot"), default="px4")


def _add_link_arguments(ap: argparse.ArgumentParser) -> None:
    """The MAVLink links: ports, addresses and signing."""
    ap.add_argument(
        "--base-port",
        type=int,
        default=14540,
        help="API link of vehicle i sends to UDP remote-host:(base+i)",
    )
    ap.add_argument(
        "--api-local-port-base",
        type=int,
        default=14580,
        help="API link of vehicle i binds (base+i); 0: any free port",
    )
    ap.add_argument(
        "--gcs-port",
        type=int,
        default=14550,
        help="GCS link sends to UDP remote-host:port (0: no GCS link)",
    )
    ap.add_argument(
        "--gcs-local-port-base",
        type=int,
        default=18570,
        help="GCS link of vehicle i binds (base+i); 0: any free port",
    )
    ap.add_argument(
        "--tcp-base-port",
        type=int,
        default=None,
        help="also listen for TCP clients on (base+i) (tcpin)",
    )
    ap.add_argument("--remote-host", default="127.0.0.1", help="where the UDP links send")
    ap.add_argument(
        "--bind",
        default="127.0.0.1",
        help="local address the MAVLink links bind (default 127.0.0.1: this computer only; "
        "0.0.0.0 or an interface's address opens them to the network)",
    )
    ap.add_argument(
        "--mavlink-signing-key",
        metavar="FILE",
        help="MAVLink 2 signing: sign every frame and drop what is not signed with this key "
        "(32 bytes or 64 hex digits; make one with: python -m companion.mavsign FILE)",
    )


def _add_start_arguments(ap: argparse.ArgumentParser) -> None:
    """The pace of sim time, the geodetic home, the start heading and the local frames."""
    ap.add_argument(
        "--speed",
        type=float,
        default=1.0,
        help="sim time per wall time (1 real time, >1 faster, 0 unpaced)",
    )
    ap.add_argument(
        "--home",
        type=_home,
        default=DEFAULT_HOME,
        help="LAT,LON,ALT of the ENU origin (default PX4 SITL's Zurich home)",
    )
    ap.add_argument(
        "--heading-deg",
        type=float,
        default=0.0,
        help="initial heading of every vehicle, NED deg (0 = north)",
    )
    ap.add_argument(
        "--shared-origin",
        action="store_true",
        help="MAVLink local frames share the ENU origin (default: each vehicle's "
        "own start point, as PX4)",
    )


def _add_param_arguments(ap: argparse.ArgumentParser) -> None:
    """Vehicle parameters and API-link stream rates."""
    ap.add_argument(
        "--param",
        type=_param,
        action="append",
        default=[],
        metavar="NAME=VALUE",
        help="set a parameter on every vehicle (repeatable)",
    )
    ap.add_argument(
        "--stream",
        type=_param,
        action="append",
        default=[],
        metavar="MESSAGE=HZ",
        help="API-link stream rate over PX4's onboard "
        "default, e.g. ATTITUDE=50 (0: off; repeatable)",
    )


def _add_run_arguments(ap: argparse.ArgumentParser) -> None:
    """How long to run, the run file, the loop chunk and the status lines."""
    ap.add_argument(
        "--duration", type=float, default=None, help="stop after this much simulated time, s"
    )
    ap.add_argument("--out", type=Path, default=None, help="directory for sim_run.npz")
    ap.add_argument("--record-hz", type=float, default=50.0)
    ap.add_argument(
        "--chunk-ms",
        type=int,
        default=8,
        help="loop chunk, ms of sim time (physics steps per loop at 1 kHz)",
    )
    ap.add_argument(
        "--status-period",
        type=float,
        default=5.0,
        help="status line every this many wall seconds (0: never)",
    )


def _add_clock_arguments(ap: argparse.ArgumentParser) -> None:
    """The obstacles' clock, the swarm clock and the wait for the clients."""
    ap.add_argument(
        "--obstacle-t0",
        type=float,
        default=0.0,
        help="sim time at which the scenario's obstacle clock starts, s",
    )
    ap.add_argument(
        "--epoch",
        type=float,
        default=None,
        help="mission epoch (swarm time, s) shared with the companions: the "
        "obstacles' clock starts at epoch + the scenario's mission.trajectory_at_s",
    )
    ap.add_argument(
        "--wait-for-clients",
        type=float,
        default=0.0,
        metavar="SECONDS",
        help="hold sim time at 0 until a client's message has arrived on every vehicle's API "
        "link (at most SECONDS of wall time)",
    )
    ap.add_argument(
        "--clock-unix0",
        type=float,
        default=None,
        help="the autopilots' Unix time (SYSTEM_TIME) at sim time 0 (default: this "
        "computer's clock at start)",
    )


def _add_sensing_arguments(ap: argparse.ArgumentParser) -> None:
    """The sensing noise, how the obstacles are presented and the Zenoh swarm bus."""
    ap.add_argument("--seed", type=int, default=0, help="sensing-noise seed")
    ap.add_argument(
        "--obstacle-sources",
        metavar="LIST",
        help="how the obstacles are presented, comma-separated: zenoh (detections on the "
        "swarm bus), adsb (ADSB_VEHICLE for obstacles marked traffic), range (OBSTACLE_DISTANCE "
        "from a 360 degree range sensor on each vehicle); default: the scenario's "
        "sensing.sources, else zenoh",
    )
    ap.add_argument(
        "--no-zenoh", action="store_true", help="do not publish detections on the Zenoh swarm bus"
    )
    ap.add_argument("--zenoh-swarm", default="flowswarm", help="swarm name (key prefix)")
    ap.add_argument("--zenoh-mode", choices=("peer", "client", "router"), default="peer")
    ap.add_argument(
        "--zenoh-listen",
        action="append",
        default=None,
        metavar="ENDPOINT",
        help="zenoh listen endpoint (repeatable; default tcp/127.0.0.1:7447 "
        "unless --zenoh-connect is given)",
    )
    ap.add_argument("--zenoh-connect", action="append", default=[], metavar="ENDPOINT")
    ap.add_argument("--zenoh-multicast", action="store_true", help="zenoh multicast scouting")


def build_arg_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="flowswarm-sim",
        description="Real-time quadcopter simulator that looks like PX4 SITL (or ArduCopter) "
        "to MAVLink clients: one MAVLink 2 endpoint per vehicle.",
    )
    for add_group in (
        _add_scenario_arguments,
        _add_link_arguments,
        _add_start_arguments,
        _add_param_arguments,
        _add_run_arguments,
        _add_clock_arguments,
        _add_sensing_arguments,
        add_security_arguments,
    ):
        add_group(ap)
    ap.add_argument("-v", "--verbose", action="store_true")
    return ap


def config_from_args(args: argparse.Namespace) -> ServerConfig:
    scenario = load_scenario(args.config) if args.config else None
    if args.obstacle_sources is not None:
        if scenario is None:
            raise ValueError("--obstacle-sources needs --config (a scenario with obstacles)")
        scenario = with_sources(scenario, args.obstacle_sources)
    return ServerConfig(
        scenario=scenario,
        n_vehicles=args.vehicles,
        autopilot=args.autopilot,
        remote_host=args.remote_host,
        bind_host=args.bind,
        base_port=args.base_port,
        api_local_port_base=args.api_local_port_base,
        gcs_port=args.gcs_port,
        gcs_local_port_base=args.gcs_local_port_base,
        tcp_base_port=args.tcp_base_port,
        speed=args.speed,
        home=args.home,
        heading_deg=args.heading_deg,
        shared_origin=args.shared_origin,
        chunk_ms=args.chunk_ms,
        record_hz=args.record_hz,
        status_period_s=args.status_period,
        obstacle_t0_s=args.obstacle_t0,
        epoch_s=args.epoch,
        clock_unix0_s=args.clock_unix0,
        wait_for_clients_s=args.wait_for_clients,
        seed=args.seed,
        params=dict(args.param),
        stream_rates=dict(args.stream),
        out_dir=args.out,
        signing_key=read_key(args.mavlink_signing_key) if args.mavlink_signing_key else None,
    )


def _make_publisher(args: argparse.Namespace) -> DetectionPublisher | None:
    if args.no_zenoh:
        return None
    listen = args.zenoh_listen
    if listen is None:
        listen = (
            [] if (args.zenoh_connect or args.zenoh_mode == "client") else ["tcp/127.0.0.1:7447"]
        )
    n = args.vehicles or (load_scenario(args.config).n_vehicles if args.config else 1)
    try:
        return ZenohDetectionPublisher(
            args.zenoh_swarm,
            args.zenoh_mode,
            listen,
            args.zenoh_connect,
            args.zenoh_multicast,
            security=security_kwargs(args, args.zenoh_swarm, n),
        )
    except ImportError as exc:
        log.warning("zenoh bus not available (%s): detections not published", exc)
    except Exception as exc:  # noqa: BLE001 - e.g. zenoh.ZError: port in use
        log.warning("zenoh bus could not open (%s): detections not published", exc)
    return None


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``python -m sim_bridge`` / ``flowswarm-sim``."""
    args = build_arg_parser().parse_args(argv)
    logging.basicConfig(
        level=logging.INFO if args.verbose else logging.WARNING,
        format="[sim] %(levelname)s %(name)s: %(message)s",
        stream=sys.stderr,
    )
    try:
        cfg = config_from_args(args)
    except (OSError, ValueError, ParamError) as exc:
        print(f"flowswarm-sim: {exc}", file=sys.stderr)
        return 2
    stop = threading.Event()

    def on_signal(signum, _frame) -> None:
        stop.set()

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    publisher = _make_publisher(args)
    try:
        server = SimServer(cfg, publisher=publisher)
    except (OSError, ValueError, ParamError) as exc:
        if publisher is not None:
            publisher.close()
        what = "cannot open the MAVLink ports" if isinstance(exc, OSError) else "bad option"
        print(f"flowswarm-sim: {what}: {exc}", file=sys.stderr)
        return 2
    for line in server.startup_lines():
        print(line, file=sys.stderr)
    print(
        f"[sim] running: {server.n} vehicle(s), {cfg.autopilot}, speed {cfg.speed:g}, "
        f"chunk {server.chunk_s * 1e3:.0f} ms, zenoh {'on' if publisher else 'off'}",
        file=sys.stderr,
        flush=True,
    )
    try:
        server.run(stop, duration_s=args.duration)
    finally:
        path = server.close()
        wall = getattr(server, "wall_s", 0.0)
        cpu = getattr(server, "cpu_s", 0.0)
        print(
            f"[sim] stopped at t={server.now_s():.2f} s; cpu {cpu:.2f} s over {wall:.2f} s "
            f"wall ({100 * cpu / max(wall, 1e-9):.1f}%)" + (f"; run file {path}" if path else ""),
            file=sys.stderr,
            flush=True,
        )
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
