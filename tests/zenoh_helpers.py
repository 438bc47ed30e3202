"""Helpers for tests with real Zenoh sessions: loopback endpoints on free ports, a factory that
opens buses (and raw router sessions) and closes them all, a waiting helper, and a subprocess peer
that is always killed by its pid and reaped.

Multicast scouting stays off everywhere; every endpoint is ``tcp/127.0.0.1:<free port>``.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import zenoh

from companion.bus import BusConfig, SwarmBus, open_session
from flowswarm_lab.ports import free_tcp_port

REPO_ROOT = Path(__file__).resolve().parent.parent
PEER_SCRIPT = Path(__file__).resolve().parent / "bus_peer.py"


def loopback_endpoint(port: int | None = None, proto: str = "tcp") -> str:
    """``<proto>/127.0.0.1:<port>`` (a free port when ``port`` is None)."""
    return f"{proto}/127.0.0.1:{free_tcp_port() if port is None else port}"


def wait_until(predicate: Callable[[], Any], timeout_s: float = 2.0, period_s: float = 0.005):
    """Poll ``predicate`` until it returns something truthy (returned) or ``timeout_s`` passes
    (returns the last falsy value)."""
    deadline = time.monotonic() + timeout_s
    while True:
        value = predicate()
        if value or time.monotonic() >= deadline:
            return value
        time.sleep(period_s)


def wait_matching(session: zenoh.Session, key: str, timeout_s: float = 3.0) -> bool:
    """Wait until ``session`` knows a subscriber matching ``key`` (a fresh session's first puts
    are lost until the remote subscriptions have propagated).

    Note: ``Publisher.matching_status`` is a ``MatchingStatus`` object (always truthy) in
    zenoh 1.10, not the ``bool`` the type stub promises: read its ``.matching``."""
    publisher = session.declare_publisher(key)

    def matching() -> bool:
        status = publisher.matching_status
        return bool(getattr(status, "matching", status))

    try:
        return bool(wait_until(matching, timeout_s))
    finally:
        publisher.undeclare()


class BusFactory:
    """Opens buses and raw sessions for one test and closes every one of them in :meth:`close`.

    ``bus()`` listens on a fresh loopback port (``bus.endpoint``) unless ``listen=False``; a port
    taken between probing and binding (``ZError``) is retried on another.
    """

    def __init__(self, swarm: str = "test") -> None:
        self.swarm = swarm
        self._buses: list[SwarmBus] = []
        self._sessions: list[zenoh.Session] = []

    def _open(
        self, make: Callable[[str | None], Any], listen: bool, proto: str = "tcp"
    ) -> tuple[Any, str | None]:
        for attempt in range(3):
            endpoint = loopback_endpoint(proto=proto) if listen else None
            try:
                return make(endpoint), endpoint
            except zenoh.ZError:
                if attempt == 2:
                    raise
        raise AssertionError("unreachable")

    def bus(
        self,
        vehicle_id: int | None,
        *,
        connect: tuple[str, ...] | list[str] = (),
        listen: bool = True,
        mode: str = "peer",
        proto: str = "tcp",
        **kwargs: Any,
    ) -> SwarmBus:
        """An open :class:`SwarmBus` listening on ``<proto>/127.0.0.1:<free port>`` (``max_age_s``
        and ``clock`` go to the bus, the other keywords to :class:`BusConfig`)."""
        bus_kw = {
            k: kwargs.pop(k) for k in ("max_age_s", "clock", "pull", "pull_capacity") if k in kwargs
        }

        def make(endpoint: str | None) -> SwarmBus:
            cfg = BusConfig(
                swarm=self.swarm,
                mode=mode,
                listen=(endpoint,) if endpoint else (),
                connect=tuple(connect),
                **kwargs,
            )
            return SwarmBus(cfg, vehicle_id, **bus_kw)

        bus, endpoint = self._open(make, listen and mode != "client", proto)
        bus.endpoint = endpoint  # type: ignore[attr-defined]
        self._buses.append(bus)
        return bus

    def router(self, endpoint: str | None = None) -> tuple[zenoh.Session, str]:
        """An in-process Zenoh router session and its listen endpoint (a free port by default)."""

        def make(free: str | None) -> zenoh.Session:
            cfg = BusConfig(swarm=self.swarm, mode="router", listen=(endpoint or free,))
            return open_session(cfg)

        session, free = self._open(make, endpoint is None)
        endpoint = endpoint or free
        self._sessions.append(session)
        assert endpoint is not None
        return session, endpoint

    def raw_session(self, connect: tuple[str, ...]) -> zenoh.Session:
        """A bare peer session connected to ``connect`` (to publish arbitrary bytes)."""
        session = open_session(BusConfig(swarm=self.swarm, connect=connect))
        self._sessions.append(session)
        return session

    def close(self) -> None:
        for bus in self._buses:
            bus.close()
        for session in self._sessions:
            if not session.is_closed():
                session.close()
        self._buses.clear()
        self._sessions.clear()


def child_pids() -> list[int]:
    """Pids of this process's children that still exist (running or zombie; Linux /proc)."""
    pids: list[int] = []
    for task in Path("/proc/self/task").iterdir():
        try:
            pids += [int(p) for p in (task / "children").read_text().split()]
        except OSError:
            continue
    return sorted(set(pids))


class PeerProcess:
    """``tests/bus_peer.py`` in a subprocess (spawned, never forked after a session is open).

    Use as a context manager: on exit the process is SIGKILLed by its pid (if still running) and
    reaped. ``wait_ready()`` blocks until the child printed ``READY`` (its bus is open).
    """

    def __init__(self, *args: str) -> None:
        env = dict(os.environ)
        env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(REPO_ROOT), env.get("PYTHONPATH")]))
        self.proc = subprocess.Popen(
            [sys.executable, str(PEER_SCRIPT), *args],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env=env,
            cwd=str(REPO_ROOT),
        )
        self.pid = self.proc.pid
        self.lines: list[str] = []  # stdout lines so far
        self._opening = threading.Event()
        self._ready = threading.Event()
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self.lines.append(line.rstrip("\n"))
            if line.startswith("OPENING"):
                self._opening.set()
            elif line.startswith("READY"):
                self._ready.set()

    def wait_opening(self, timeout_s: float = 10.0) -> None:
        """Block until the child is about to open its session (imports done)."""
        if not self._opening.wait(timeout_s):
            raise AssertionError(f"peer {self.pid} never started: {self.stderr_tail()}")

    def wait_ready(self, timeout_s: float = 10.0) -> None:
        """Block until the child's session is open and its token declared."""
        if not self._ready.wait(timeout_s):
            raise AssertionError(f"peer {self.pid} not ready: {self.stderr_tail()}")

    @property
    def ready(self) -> bool:
        return self._ready.is_set()

    def stderr_tail(self) -> str:
        if self.proc.poll() is None or self.proc.stderr is None:
            return "(still running)"
        return self.proc.stderr.read()[-2000:]

    def kill(self) -> None:
        """SIGKILL by pid (if not yet reaped) and reap."""
        if self.proc.returncode is None:
            try:
                os.kill(self.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            self.proc.wait(timeout=10)
        self._reader.join(timeout=2)
        for stream in (self.proc.stdout, self.proc.stderr):
            if stream is not None:
                stream.close()

    @property
    def reaped(self) -> bool:
        """The child has ended and been waited for (no zombie, no running process)."""
        return self.proc.returncode is not None

    def __enter__(self) -> PeerProcess:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.kill()
