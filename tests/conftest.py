"""Shared pytest fixtures and hooks. One section per concern; add yours under a new heading."""

from __future__ import annotations

import sys

import pytest

# ============================================================================ Zenoh swarm bus
# Zenoh callback threads keep the interpreter alive at exit while a session is open (the run
# would hang after the last test), so every test session is opened through companion.bus
# (registered) and closed by its fixture; the hook below is the safety net for leaks.


@pytest.fixture
def bus_factory():
    """A :class:`zenoh_helpers.BusFactory` whose buses and sessions are closed after the
    test (swarm name "test"; loopback endpoints on free ports; multicast off)."""
    from zenoh_helpers import BusFactory

    factory = BusFactory("test")
    try:
        yield factory
    finally:
        factory.close()


def pytest_sessionfinish(session, exitstatus):
    """Close any zenoh session a test leaked (only if the bus module was used at all)."""
    bus = sys.modules.get("companion.bus")
    if bus is not None:
        leaked = bus.close_all_sessions()
        if leaked:
            print(f"\nconftest: closed {leaked} leaked zenoh session(s)", file=sys.stderr)
