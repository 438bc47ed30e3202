"""Who has the vehicle: the companion's engagement as a small state machine, free of I/O.

The pilot (RC), the ground station and the autopilot's own failsafes have the last word. The
companion takes the vehicle once and gives it back at the first sign that someone else wants it:

================  =====================================================================
``standby``       on the ground, or in the air before the companion has engaged. Arming
                  and take-off are allowed only in the mission's take-off window, and only
                  for a vehicle that has not flown yet.
``engaging``      requesting OFFBOARD (PX4) or GUIDED (ArduPilot): one request every
                  ``retry_s``, at most ``attempts`` of them; from the start of form-up on PX4,
                  from the take-off window on ArduPilot (whose take-off is flown in GUIDED).
``engaged``       the autopilot reports the mode: guidance flies the vehicle. A change to a
                  mode the companion did not command (RC switch, GCS, failsafe) latches
                  ``yielded``; the land phase's LAND is commanded and is not a change.
``yielded``       hands off: no mode request, no arming, no take-off, no LAND. The pilot or
                  GCS hands the vehicle back by selecting OFFBOARD/GUIDED again: ``engaged``.
``gave_up``       the mode never came within the attempts: hands off, as ``yielded``.
``grounded``      the vehicle flew, then landed and disarmed (or missed the take-off
                  window): it stays on the ground for the rest of the mission.
================  =====================================================================

:class:`VehicleAuthority` is fed one :class:`Observation` per tick and answers what the companion
may do; every transition comes back as an event (kind, fields) for the events file and a
STATUSTEXT. Its state can be saved and restored, so that a restarted companion process keeps a
latch (``yielded``, ``gave_up``, ``grounded``) that its predecessor set.
"""

from __future__ import annotations

import enum
import json
import math
import os
from dataclasses import dataclass
from pathlib import Path

from companion.mission import Phase


class Authority(enum.Enum):
    STANDBY = "standby"
    ENGAGING = "engaging"
    ENGAGED = "engaged"
    YIELDED = "yielded"
    GAVE_UP = "gave_up"
    GROUNDED = "grounded"


#: States in which the companion commands nothing (a latch an operator releases by handing over,
#: except ``grounded``, which lasts the mission).
HANDS_OFF = frozenset({Authority.YIELDED, Authority.GAVE_UP, Authority.GROUNDED})


class ModeKind(enum.Enum):
    """The autopilot's mode as the companion tells them apart."""

    OURS = "ours"  # OFFBOARD (PX4) / GUIDED (ArduPilot): setpoints are flown
    TAKEOFF = "takeoff"  # PX4 AUTO.TAKEOFF (commanded by the companion in the take-off window)
    LAND = "land"  # PX4 AUTO.LAND / ArduPilot LAND
    OTHER = "other"  # anything else: hold, position, manual, return, ...


@dataclass(frozen=True)
class Observation:
    """What the autopilot reports at one tick."""

    phase: Phase
    armed: bool
    in_air: bool
    mode: ModeKind
    mode_name: str = ""  # for the events (e.g. "AUTO.LOITER")
    #: a mode request of the companion's is still being retried (no answer yet)
    request_pending: bool = False


@dataclass(frozen=True)
class Transition:
    """One change of state: an event (``kind`` plus ``fields``) and the STATUSTEXT ``text``."""

    kind: str
    text: str
    severity: int  # MAV_SEVERITY: 4 warning, 5 notice, 6 info
    fields: dict


class VehicleAuthority:
    """The engagement state machine (see the module docstring).

    ``engage_phase``: the phase from which the companion requests its mode (``FORM_UP`` for PX4,
    ``TAKEOFF`` for ArduPilot). ``attempts`` mode requests at most, one per ``retry_s`` seconds of
    the caller's clock (the ``now_s`` passed in).
    """

    def __init__(
        self,
        engage_phase: Phase = Phase.FORM_UP,
        attempts: int = 10,
        retry_s: float = 1.0,
        state: Authority = Authority.STANDBY,
        flown: bool = False,
    ) -> None:
        if attempts < 1 or not (math.isfinite(retry_s) and retry_s > 0):
            raise ValueError("attempts must be >= 1 and retry_s > 0")
        self.engage_phase = engage_phase
        self.attempts = int(attempts)
        self.retry_s = float(retry_s)
        self.state = state
        #: the vehicle has been in the air under this mission (never takes off again once down)
        self.flown = flown
        self.requests = 0  # mode requests made while engaging
        self._last_request_s = -math.inf
        self._land_commanded = False
        self.land_acked = False

    # --- questions ---------------------------------------------------------------------------
    @property
    def hands_off(self) -> bool:
        return self.state in HANDS_OFF

    def may_take_off(self, phase: Phase) -> bool:
        """Arm and take off: only in the take-off window, never after the vehicle has flown."""
        return phase is Phase.TAKEOFF and not self.flown and not self.hands_off

    @property
    def guiding(self) -> bool:
        """The vehicle flies the companion's setpoints (it is in OFFBOARD/GUIDED for us)."""
        return self.state is Authority.ENGAGED

    def may_land(self) -> bool:
        """Send LAND (land phase): while engaged, until the autopilot acknowledged one."""
        return self.state is Authority.ENGAGED and not self.land_acked

    def mode_request_due(self, now_s: float) -> bool:
        """True when a mode request should go out now (and counts it). Ask only when the
        previous request has been answered or has timed out."""
        if (
            self.state is not Authority.ENGAGING
            or self.requests >= self.attempts
            or now_s - self._last_request_s < self.retry_s
        ):
            return False
        self._last_request_s = now_s
        self.requests += 1
        return True

    # --- commands the companion made ----------------------------------------------------------
    def on_land_sent(self) -> None:
        self._land_commanded = True

    def on_land_ack(self, accepted: bool) -> None:
        self.land_acked = self.land_acked or accepted

    # --- the tick ------------------------------------------------------------------------------
    def update(self, now_s: float, obs: Observation) -> list[Transition]:
        """Advance on this tick's observation; the transitions made (usually none)."""
        out: list[Transition] = []
        if obs.in_air:
            self.flown = True
        s = self.state
        if s is not Authority.GROUNDED and self.flown and not obs.in_air and not obs.armed:
            return self._to(Authority.GROUNDED, "landed and disarmed: stays on the ground", 5, out)
        if s is Authority.STANDBY:
            if obs.mode is ModeKind.OURS and (obs.in_air or obs.phase is self.engage_phase):
                self._to(Authority.ENGAGED, f"engaged ({obs.mode_name})", 6, out)
            elif self._engage_window(obs.phase) and (
                obs.in_air or self.engage_phase is Phase.TAKEOFF
            ):
                self._to(Authority.ENGAGING, "engaging", 6, out)
            elif obs.phase in (Phase.FORM_UP, Phase.TRAJECTORY) and not (
                obs.in_air or obs.armed  # (armed on the ground: a take-off under way)
            ):
                self._to(
                    Authority.GROUNDED, "missed the take-off window: stays on the ground", 4, out
                )
        elif s is Authority.ENGAGING:
            if obs.mode is ModeKind.OURS:
                self._to(Authority.ENGAGED, f"engaged ({obs.mode_name})", 6, out)
            elif (
                self.requests >= self.attempts
                and not obs.request_pending
                and now_s - self._last_request_s >= self.retry_s
            ):
                self._to(
                    Authority.GAVE_UP,
                    f"no {self._ours()} after {self.requests} requests: gave up",
                    4,
                    out,
                )
        elif s is Authority.ENGAGED:
            commanded = obs.mode is ModeKind.OURS or (
                obs.mode is ModeKind.LAND and self._land_commanded
            )
            if not commanded:
                self._to(Authority.YIELDED, f"yielded to {obs.mode_name or obs.mode.value}", 4, out)
        elif s in (Authority.YIELDED, Authority.GAVE_UP):
            if obs.mode is ModeKind.OURS and obs.in_air:
                self._land_commanded = self.land_acked = False
                self._to(Authority.ENGAGED, f"handed back ({obs.mode_name}): resuming", 5, out)
        return out

    def _engage_window(self, phase: Phase) -> bool:
        order = (Phase.TAKEOFF, Phase.FORM_UP, Phase.TRAJECTORY)
        return phase in order and order.index(phase) >= order.index(self.engage_phase)

    def _ours(self) -> str:
        return "GUIDED" if self.engage_phase is Phase.TAKEOFF else "OFFBOARD"

    def _to(self, state: Authority, text: str, severity: int, out: list[Transition]):
        old, self.state = self.state, state
        out.append(
            Transition(
                kind=state.value,
                text=f"flowswarm: {text}",
                severity=severity,
                fields={"from": old.value, "to": state.value, "requests": self.requests},
            )
        )
        return out

    # --- persistence (a restarted process keeps the latch) ---------------------------------
    def save(self, path: Path, mission: float) -> None:
        """Write the state of the mission ``mission`` (its epoch) atomically (a temporary file,
        then a rename)."""
        tmp = path.with_name(path.name + ".tmp")
        d = {"mission": mission, "state": self.state.value, "flown": self.flown}
        tmp.write_text(json.dumps(d))
        os.replace(tmp, path)

    @staticmethod
    def load(path: Path, mission: float) -> tuple[Authority, bool]:
        """(state, flown) saved by a predecessor in the same mission; ``(STANDBY, False)`` when
        there is none (or it belongs to another mission). A predecessor's ``engaging`` or
        ``engaged`` restarts as ``standby``: the new process engages again, once."""
        try:
            d = json.loads(path.read_text())
            if d["mission"] != mission:
                return Authority.STANDBY, False
            state, flown = Authority(d["state"]), bool(d["flown"])
        except (OSError, ValueError, KeyError, TypeError):
            return Authority.STANDBY, False
        if state not in HANDS_OFF:
            state = Authority.STANDBY
        return state, flown
