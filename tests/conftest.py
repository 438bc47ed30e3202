"""Shared pytest fixtures and hooks. One section per concern; add yours under a new heading."""

from __future__ import annotations

import sys

import pytest

# ============================================================================ Zenoh swarm bus
# Zenoh callback threads keep the interpreter alive at exit while a session is open (the run
# would hang after the last test), so every test session is opened through companion.bus
# (registered) and closed by its fixture; a module that leaks one fails.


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


@pytest.fixture(autouse=True, scope="module")
def no_leaked_zenoh_sessions(request):
    """A test module that leaves a zenoh session open fails (its last test errors in
    teardown); the sessions are closed first, so the run goes on and exits. Module scope: the
    module's own fixtures, torn down before this one, may share sessions between its tests."""
    yield
    bus = sys.modules.get("companion.bus")
    if bus is not None:
        leaked = bus.close_all_sessions()
        if leaked:
            pytest.fail(f"{request.module.__name__} leaked {leaked} zenoh session(s)")
