"""Algorithm 1 of the paper in one place: from vehicle states, the formation reference and the
obstacle estimates to the commanded force of every vehicle.

    f_cmd = f_h + f_s + f_g + f_c

* ``f_s``: slot tracking towards ``r_i,d = r_f + T_L^I s_i`` (:func:`command.slot_force`);
* ``f_h = K_h (v_h - v_i)``: tracking of the flow induced by the obstacles
  (:func:`flow.induced_velocity`); the freestream is the reference velocity ``v_i,d`` by default
  (the paper's own velocity as freestream collides: README, "What the paper gets wrong";
  ``freestream: vehicle`` gives Algorithm 1 literally, ``v_inf = v_i``);
* ``f_g = [0, 0, m g]``: gravity compensation;
* ``f_c``: the VRB constraint force (:func:`vrb.constraint_forces`) computed from the applied force
  ``f_e = f_u - f_g = f_h + f_s`` (Algorithm 1; gravity cancels, see ``vrb``).

Pure: every input is an argument, nothing is kept between calls except what the caller keeps (the
slot assignment in :class:`Formation` and the constraint integral). ENU (z up), SI units.
"""

from __future__ import annotations

import functools
import itertools
from dataclasses import dataclass

import numpy as np

from companion.guidance.avoidance import AVOIDANCE_LAWS, avoidance_field
from companion.guidance.command import gravity_force, slot_force
from companion.guidance.flow import (
    FlowGains,
    FlowResult,
    ObstacleSet,
    chain_columns,
    induced_velocity,
    obstacle_columns,
)
from companion.guidance.kernels import blend_tail, law_step
from companion.guidance.reference import FormationState, packed_reference, vehicle_references
from companion.guidance.slots import assign_slots
from companion.guidance.vrb import (
    DENSE_MAX_VEHICLES,
    as_edge_array,
    constraint_forces_with_errors,
    edge_lengths,
    rigid_edges_for_slots,
)


@dataclass(frozen=True)
class LawGains:
    """The gains of Algorithm 1 (paper Table 3 names; SI)."""

    k_h: float = 0.3  # N/(m/s)
    buffer_m: float = 1.0
    freestream: str = "reference"  # "reference" | "vehicle"
    ellipsoid_model: str = "lamb"
    kp: float = 0.5  # 1/s^2, per unit mass
    kd: float = 1.2  # 1/s
    alpha: float = 1.0
    beta: float = 1.0
    gamma: float = 0.0
    min_freestream_mps: float = 0.05
    sensing_radius_m: float = 10.0
    sensing_half_height_m: float = 3.0
    # Relative Tikhonov damping of J M^-1 J^T. In flight, vehicles pass through near-flat and
    # near-collinear configurations (forming up from random starts) where a tiny damping lets f_c
    # grow without bound. 1e-3 caps it at a bias below 1e-3 relative (measured on delta_formup with
    # the flow term: identical form-up for 1e-4 .. 1e-2; 1e-6 diverged within 1 s).
    vrb_damping: float = 1e-3
    # Avoidance blending (see formation_command): "paper" sums f_h and f_s as Algorithm 1 does;
    # "blend" hands an avoiding vehicle from its slot to the flow.
    blending: str = "blend"
    # Avoidance law (companion.guidance.avoidance.AVOIDANCE_LAWS): "flow" is the paper's (exact
    # ellipsoids); the others are the rivals of the evaluation, behind the same interface.
    avoidance: str = "flow"
    activity_scale: float = 0.05  # deflection / |U| at which a vehicle counts as fully avoiding
    activity_decay_s: float = 2.0  # time constant of the hand-back to the slot
    edge_hold_fraction: float = 0.75  # a released edge is re-taken below this fraction of length
    release_slot_error_m: tuple[float, float] = (0.3, 1.0)  # edge release latched beyond 1.0 m
    release_decay_s: float = 1.0
    # flowswarm's own law (FlowGains; 0 = the paper's Algorithm 1; PRESETS switches them)
    gate_width: float = 0.0
    miss_gate: float = 0.0
    side_offset: float = 0.0
    peer_radius_m: float = 0.0
    peer_buffer_m: float = 0.5
    # 1/s: with "blend", an avoiding vehicle (activity a) tracks the flow's velocity with
    # kd + a avoid_kd instead of kd, so the flow is followed in time; the slot's dynamics, once
    # the vehicle is handed back (a = 0), are the paper's
    avoid_kd: float = 0.0

    def __post_init__(self) -> None:
        if self.freestream not in ("reference", "vehicle"):
            raise ValueError(
                f"freestream must be 'reference' or 'vehicle', got {self.freestream!r}"
            )
        if self.avoidance not in AVOIDANCE_LAWS:
            raise ValueError(
                f"avoidance must be one of {', '.join(AVOIDANCE_LAWS)}, got {self.avoidance!r}"
            )
        if self.blending not in ("paper", "blend"):
            raise ValueError(f"blending must be 'paper' or 'blend', got {self.blending!r}")
        lo, hi = self.release_slot_error_m
        if not 0.0 <= lo < hi:
            raise ValueError(f"release_slot_error_m must be 0 <= lo < hi, got {(lo, hi)}")
        if not self.avoid_kd >= 0.0:
            raise ValueError(f"avoid_kd must be >= 0, got {self.avoid_kd!r}")

    @functools.cached_property
    def flow_gains(self) -> FlowGains:
        return FlowGains(
            k_h=self.k_h,
            buffer_m=self.buffer_m,
            sensing_radius_m=self.sensing_radius_m,
            sensing_half_height_m=self.sensing_half_height_m,
            min_freestream_mps=self.min_freestream_mps,
            ellipsoid_model=self.ellipsoid_model,  # type: ignore[arg-type]
            gate_width=self.gate_width,
            miss_gate=self.miss_gate,
            side_offset=self.side_offset,
            peer_radius_m=self.peer_radius_m,
            peer_buffer_m=self.peer_buffer_m,
        )


    @functools.cached_property
    def _flow_params(self) -> np.ndarray:
        """The flow's gains as :func:`kernels.law_step` takes them."""
        g = self.flow_gains
        return np.array([g.k_h, g.sensing_radius_m, g.sensing_half_height_m,
                         g.min_freestream_mps**2, g.min_escape_speed_mps, g.escape_ramp,
                         g.gate_width, g.miss_gate, g.side_offset])  # fmt: skip

    @functools.cached_property
    def _law_params(self) -> np.ndarray:
        """The blended law's gains in :func:`kernels.blend_tail`'s order, gravity left out
        (kp, kd, then activity_scale .. damping, avoid_kd)."""
        lo, hi = self.release_slot_error_m
        return np.array([self.kp, self.kd, self.activity_scale, self.activity_decay_s, lo, hi,
                         self.release_decay_s, self.edge_hold_fraction, self.alpha, self.beta,
                         self.gamma, self.vrb_damping, self.avoid_kd], dtype=float)  # fmt: skip


#: flowswarm's own law (``guidance.preset: flowswarm``, the default of a scenario that names no
#: preset): the flow field made to win (docs/results.md, section 2). Its options (FlowGains
#: documents each): the smooth risk gate, the miss-distance gate, the side choice on the
#: stagnation line, the peers as moving doublets (the contact distance of two 0.22 m vehicles,
#: 0.44 m, plus a 0.3 m buffer); and the tail's gains that the campaign's tuning procedure
#: chose for it (flowswarm_lab.tuning, on seeds disjoint from the reported ones): slot gains
#: kp/kd, the hand-back time and the avoidance velocity gain.
_FLOWSWARM: dict[str, float] = {
    "gate_width": 0.3, "miss_gate": 1.5, "side_offset": 0.3, "peer_radius_m": 0.44,
    "peer_buffer_m": 0.3, "kp": 2.0, "kd": 2.8, "activity_decay_s": 1.0, "avoid_kd": 4.0,
}  # fmt: skip

#: The law's presets: what each sets unless the scenario gives the value itself. ``paper`` is
#: Algorithm 1 with the paper's flow, every value flowswarm's sets back at LawGains' defaults
#: (section III's reproduction).
PRESETS: dict[str, dict[str, float]] = {
    "paper": {k: LawGains.__dataclass_fields__[k].default for k in _FLOWSWARM},
    "flowswarm": _FLOWSWARM,
}


#: The preset of a scenario whose guidance section names none.
DEFAULT_PRESET = "flowswarm"


def preset_gains(preset: str, **values) -> LawGains:
    """:class:`LawGains` of ``preset`` (:data:`PRESETS`), with ``values`` taking precedence."""
    if preset not in PRESETS:
        raise ValueError(f"unknown guidance preset {preset!r} (known: {', '.join(PRESETS)})")
    return LawGains(**{**PRESETS[preset], **values})


@dataclass(frozen=True)
class Formation:
    """A formation as flown: the slot of each vehicle and the rigid graph over the vehicles.

    ``slots_local_m[i]`` is vehicle i's slot in the formation frame; ``edges`` (3N-6, 2) are
    vehicle pairs chosen rigid for this geometry; ``lengths`` the desired distances along them.
    """

    slots_local_m: np.ndarray  # (N, 3)
    edges: np.ndarray  # (m, 2) intp
    lengths: np.ndarray  # (m,)

    @property
    def n(self) -> int:
        return int(self.slots_local_m.shape[0])

    @functools.cached_property
    def _compiled_graph(self) -> tuple[np.ndarray, np.ndarray] | None:
        """``(edges, lengths)`` as the compiled law takes them (contiguous intp / float), or None
        where it does not apply: no edges, more than DENSE_MAX_VEHICLES, an edge that is not
        two distinct vehicles of the formation, a zero or non-finite length. Checked once per
        formation (the kernel does not bound-check indices)."""
        e = np.ascontiguousarray(self.edges, dtype=np.intp)
        d = np.ascontiguousarray(self.lengths, dtype=float)
        n = self.n
        if not (0 < e.shape[0] and n <= DENSE_MAX_VEHICLES) or e.ndim != 2 or e.shape[1] != 2:
            return None
        if d.shape != (e.shape[0],) or not (np.all(np.isfinite(d)) and np.all(d > 0.0)):
            return None
        if np.any(e[:, 0] == e[:, 1]) or e.min() < 0 or e.max() >= n:
            return None
        return e, d

    @classmethod
    def allocate(
        cls, slots_local_m: np.ndarray, positions: np.ndarray, reference: FormationState
    ) -> Formation:
        """Optimal slot allocation (eq. total_min_slot_allocation) of the vehicles at
        ``positions`` (N, 3, inertial) to ``slots_local_m`` (K >= N, formation frame), then the
        rigid graph of the assigned slots. Deterministic: every companion that runs it on the same
        data gets the same formation."""
        local = (positions - reference.position) @ reference.rotation  # T_L^I^T (r - r_f)
        assignment = assign_slots(local, slots_local_m)
        return cls.from_slots(np.asarray(slots_local_m, dtype=float)[assignment])

    @classmethod
    def from_slots(cls, slots_local_m: np.ndarray) -> Formation:
        """The formation with vehicle i in slot ``slots_local_m[i]``."""
        s = np.asarray(slots_local_m, dtype=float)
        n = s.shape[0]
        if n < 2:
            edges = np.zeros((0, 2), dtype=np.intp)
        else:
            try:
                edges = as_edge_array(rigid_edges_for_slots(s))
            except ValueError:
                # (Nearly) collinear slots, e.g. the members left of a delta after departures
                # or while peers join one by one: no triangle to build on. Every pairwise
                # distance then fixes the line of vehicles (its spin about itself moves no
                # point); the damped VRB solve takes the redundant constraints.
                edges = as_edge_array(list(itertools.combinations(range(n), 2)))
        return cls(s, edges, edge_lengths(s, edges))


@dataclass(frozen=True, eq=False)
class LawState:
    """What the law carries from one tick to the next (the caller keeps it; nothing is hidden).

    * ``integral`` (m,) m s: running integral of the constraint errors (Baumgarte gamma term);
    * ``activity`` (N,) in [0, 1]: how much each vehicle is avoiding (:func:`avoidance_activity`);
    * ``release`` (N,) in [0, 1]: how far each vehicle's rigid-graph edges are released; it follows
      ``activity`` up at once, and comes down only once the vehicle is back near its slot.
    """

    integral: np.ndarray
    activity: np.ndarray
    release: np.ndarray

    @classmethod
    def initial(cls, formation: Formation) -> LawState:
        n, m = formation.n, formation.edges.shape[0]
        return cls(np.zeros(m), np.zeros(n), np.zeros(n))


@dataclass(frozen=True, eq=False)
class LawOutput:
    """Every term of one tick (N vehicles; inertial, SI), and the state for the next tick."""

    f_cmd: np.ndarray
    f_h: np.ndarray
    f_s: np.ndarray
    f_g: np.ndarray
    f_c: np.ndarray
    r_d: np.ndarray
    v_d: np.ndarray
    a_d: np.ndarray
    flow: FlowResult
    c: np.ndarray  # (m,) constraint errors, m
    c_dot: np.ndarray  # (m,) m/s
    edge_weights: np.ndarray  # (m,) in [0, 1]
    state: LawState  # for the next tick


def avoidance_activity(
    flow: FlowResult,
    freestream: np.ndarray,
    gains: LawGains,
    previous: np.ndarray | None = None,
    dt_s: float = 0.0,
) -> np.ndarray:
    """How much each vehicle is avoiding, (N,) in [0, 1].

    Instantaneous: the flow's deflection ``|v_h - v_inf|`` relative to ``activity_scale`` times the
    freestream speed (at least 0.5 m/s), clipped to 1 (1 also whenever the vehicle is inside a
    buffered body). It rises at once and decays with ``activity_decay_s``, so a vehicle is handed
    back to its slot gradually after the obstacle has passed and its flow switched off.
    """
    speed = np.maximum(np.linalg.norm(freestream, axis=1), 0.5)
    inst = np.clip(flow.deflection / (gains.activity_scale * speed), 0.0, 1.0)
    inst = np.where(flow.inside.any(axis=1), 1.0, inst)
    if previous is None:
        return inst
    return np.maximum(inst, previous * np.exp(-dt_s / gains.activity_decay_s))


def edge_release(
    activity: np.ndarray,
    previous: np.ndarray,
    slot_error_m: np.ndarray,
    gains: LawGains,
    dt_s: float,
) -> np.ndarray:
    """(N,) release of each vehicle's edges: at least its avoidance activity, and latched while
    the vehicle is far from its slot. With ``s = clip((e - e_lo) / (e_hi - e_lo), 0, 1)`` of the
    slot error ``e``, the latch decays as ``exp(-dt (1 - s) / release_decay_s)``: not at all beyond
    ``e_hi``, with ``release_decay_s`` within ``e_lo``.

    Why: after an avoidance the rigid graph would hold whatever shape the formation was pushed
    into (a distance graph fixes shape only up to flips and folds), fighting the slot force for
    tens of seconds. Released, the vehicle returns to its slot on ``f_s`` and the graph takes it
    back there.
    """
    lo, hi = gains.release_slot_error_m
    s = np.clip((slot_error_m - lo) / (hi - lo), 0.0, 1.0)
    latched = previous * np.exp(-dt_s * (1.0 - s) / gains.release_decay_s)
    return np.maximum(activity, latched)


def _edge_weights(
    positions: np.ndarray, formation: Formation, release: np.ndarray, hold_fraction: float
) -> np.ndarray:
    """Weight of each rigid-graph edge in [0, 1]: ``1 - max(release_i, release_j)`` releases the
    edges of an avoiding vehicle, but an edge whose length drops below ``hold_fraction`` of its
    desired length is taken back (fully at half that), so released vehicles cannot close on each
    other."""
    e = formation.edges
    weight = 1.0 - np.maximum(release[e[:, 0]], release[e[:, 1]])
    dist = np.linalg.norm(positions[e[:, 0]] - positions[e[:, 1]], axis=1)
    d_hold = hold_fraction * formation.lengths
    hold = np.clip((d_hold - dist) / (0.5 * d_hold), 0.0, 1.0)
    return np.maximum(weight, hold)


def formation_command(
    reference: FormationState,
    positions: np.ndarray,
    velocities: np.ndarray,
    masses: np.ndarray,
    formation: Formation,
    obstacles: ObstacleSet,
    gains: LawGains,
    gravity_mps2: float = 9.81,
    state: LawState | None = None,
    dt_s: float = 0.0,
    *,
    compiled: bool = True,
) -> LawOutput:
    """One tick of Algorithm 1 for every vehicle of ``formation``.

    ``state`` is the previous tick's ``out.state`` (None on the first tick) and ``dt_s`` the time
    since it. The constraint integral is advanced here (``integral += c dt``).

    Blending. Summed as the paper does (``blending="paper"``), ``f_s`` pulls an avoiding vehicle
    back towards its slot, which the obstacle is crossing, and ``f_c`` spreads the avoiding
    vehicle's ``f_h`` over the rigid formation (1/N of it reaches the vehicle): with Table 3's gains
    the delta flies through both obstacles (tests/test_law.py shows it). With ``"blend"`` (default),
    a vehicle's avoidance activity ``a`` (:func:`avoidance_activity`) hands it from the slot to the
    flow: ``f_s = m (a_d + (1 - a) kp (r_d - r) + kd (v_h - v))`` tracks the induced velocity
    instead of the slot's, and its rigid-graph edges are released (:func:`edge_release`); the
    formation re-forms as ``a`` decays and the vehicle regains its slot.

    ``compiled``: with ``"blend"``, a formation of at most DENSE_MAX_VEHICLES with edges and a
    damped solve, everything after the avoidance field runs in the compiled kernel
    :func:`kernels.blend_tail` (the same arithmetic; ``tests/test_kernels.py`` holds it to this
    numpy code); False forces the numpy code.
    """
    prev = LawState.initial(formation) if state is None else state
    if compiled and gains.blending == "blend":
        out = _compiled_law(reference, positions, velocities, masses, formation, obstacles,
                            gains, gravity_mps2, prev, dt_s)  # fmt: skip
        if out is not None:
            return out
    r_d, v_d, a_d = vehicle_references(reference, formation.slots_local_m)
    freestream = v_d if gains.freestream == "reference" else velocities
    flow = avoidance_field(
        gains.avoidance, positions, velocities, freestream, obstacles, gains.flow_gains
    )
    if compiled and gains.blending == "blend":
        out = _compiled_tail(
            positions, velocities, masses, formation, gains, gravity_mps2, prev, dt_s,
            r_d, v_d, a_d, freestream, flow,
        )  # fmt: skip
        if out is not None:
            return out
    return _numpy_tail(
        positions, velocities, masses, formation, gains, gravity_mps2, prev, dt_s,
        r_d, v_d, a_d, freestream, flow,
    )  # fmt: skip


def _numpy_tail(
    positions: np.ndarray, velocities: np.ndarray, masses: np.ndarray, formation: Formation,
    gains: LawGains, gravity_mps2: float, prev: LawState, dt_s: float, r_d: np.ndarray,
    v_d: np.ndarray, a_d: np.ndarray, freestream: np.ndarray, flow: FlowResult,
) -> LawOutput:  # fmt: skip
    """formation_command after the flow field in numpy: the paper's sum, or the blended law
    (the reference of :func:`kernels.blend_tail`)."""
    f_h = flow.force
    if gains.blending == "paper":
        act = release = np.zeros(formation.n)
        f_s = slot_force(positions, velocities, r_d, v_d, a_d, masses, gains.kp, gains.kd)
    else:
        act = avoidance_activity(flow, freestream, gains, prev.activity, dt_s)
        slot_error = np.linalg.norm(positions - r_d, axis=1)
        release = edge_release(act, prev.release, slot_error, gains, dt_s)
        kp = gains.kp * (1.0 - act)
        kd = gains.kd + act * gains.avoid_kd
        f_s = slot_force(positions, velocities, r_d, flow.velocity, a_d, masses, kp, kd)
    f_g = gravity_force(masses, gravity_mps2)
    if formation.edges.shape[0]:
        edge_w = (
            np.ones(formation.edges.shape[0])
            if gains.blending == "paper"
            else _edge_weights(positions, formation, release, gains.edge_hold_fraction)
        )
        f_c, c, c_dot = constraint_forces_with_errors(
            positions,
            velocities,
            masses,
            formation.edges,
            formation.lengths,
            f_h + f_s,
            gains.alpha,
            gains.beta,
            gains.gamma,
            prev.integral,
            damping=gains.vrb_damping,
            edge_weights=None if gains.blending == "paper" else edge_w,
        )
    else:
        f_c = np.zeros_like(f_s)
        c = c_dot = edge_w = np.zeros(0)
    nxt = LawState(prev.integral + c * dt_s, act, release)
    return LawOutput(
        f_h + f_s + f_g + f_c, f_h, f_s, f_g, f_c, r_d, v_d, a_d, flow, c, c_dot, edge_w, nxt
    )


def _f64(x, shape: tuple[int, ...]) -> np.ndarray | None:
    """``x`` as a contiguous float array of ``shape`` (None if it is not of that shape)."""
    a = np.ascontiguousarray(x, dtype=float)
    return a if a.shape == shape else None


def _compiled_graph(formation: Formation, gains: LawGains) -> tuple[np.ndarray, np.ndarray] | None:
    """The formation's graph as the compiled blended law takes it, or None where that law does
    not apply (no compiled graph, no damped solve, no edge hold)."""
    if not (gains.vrb_damping > 0.0 and gains.edge_hold_fraction > 0.0):
        return None
    return formation._compiled_graph


def _compiled_inputs(
    positions: np.ndarray, velocities: np.ndarray, masses: np.ndarray, prev: LawState,
    n: int, m: int,
) -> tuple[np.ndarray, ...] | None:  # fmt: skip
    """Positions, velocities, masses and the carried state as the kernels take them, or None
    when a shape does not fit the formation (the numpy code then says what is wrong)."""
    arrays = (
        _f64(positions, (n, 3)),
        _f64(velocities, (n, 3)),
        _f64(np.broadcast_to(np.asarray(masses, dtype=float), (n,)), (n,)),
        _f64(prev.activity, (n,)),
        _f64(prev.release, (n,)),
        _f64(prev.integral, (m,)),
    )
    return None if any(a is None for a in arrays) else arrays


def _compiled_law(
    reference: FormationState, positions: np.ndarray, velocities: np.ndarray,
    masses: np.ndarray, formation: Formation, obstacles: ObstacleSet, gains: LawGains,
    gravity_mps2: float, prev: LawState, dt_s: float,
) -> LawOutput | None:  # fmt: skip
    """formation_command in one compiled call (:func:`kernels.law_step`) where it applies:
    one reference time, the flow law past spheres only, a compiled graph with a damped solve,
    finite input; None elsewhere (the stage-by-stage path then runs)."""
    graph = _compiled_graph(formation, gains)
    if (
        graph is None
        or gains.avoidance != "flow"
        or reference.rotation.ndim != 2
        or not bool(obstacles.is_sphere.all())
    ):
        return None
    n, k = formation.n, len(obstacles)
    inputs = _compiled_inputs(positions, velocities, masses, prev, n, graph[0].shape[0])
    if inputs is None:
        return None
    r, v, mass, activity, release, integral = inputs
    cols = chain_columns(r, v, obstacles, gains.flow_gains)
    kc = cols.owner.shape[0]
    res = law_step(
        _f64(formation.slots_local_m, (n, 3)), packed_reference(reference), r, v, mass,
        gains.freestream == "reference", _f64(cols.position, (kc, 3)),
        _f64(cols.velocity, (kc, 3)), _f64(cols.bound, (kc,)), cols.buffer, cols.owner,
        gains._flow_params, activity, release, integral, graph[0], graph[1], float(dt_s),
        float(gravity_mps2), gains._law_params, k,
    )  # fmt: skip
    (ok, r_d, v_d, a_d, v_h, f_h, active, inside, deflection, order,
     f_cmd, f_s, f_g, f_c, c, c_dot, edge_w, integral, act, rel) = res  # fmt: skip
    if not ok:
        return None
    active, inside, order = obstacle_columns(active, inside, order, k)
    flow = FlowResult(v_h, f_h, active, inside, deflection, order)
    return LawOutput(
        f_cmd, f_h, f_s, f_g, f_c, r_d, v_d, a_d, flow, c, c_dot, edge_w,
        LawState(integral, act, rel),
    )  # fmt: skip


def _compiled_tail(
    positions: np.ndarray,
    velocities: np.ndarray,
    masses: np.ndarray,
    formation: Formation,
    gains: LawGains,
    gravity_mps2: float,
    prev: LawState,
    dt_s: float,
    r_d: np.ndarray,
    v_d: np.ndarray,
    a_d: np.ndarray,
    freestream: np.ndarray,
    flow: FlowResult,
) -> LawOutput | None:
    """formation_command after the flow field by :func:`kernels.blend_tail`; None where that
    does not apply (see ``compiled``) or an input is not finite (the numpy code then raises)."""
    graph = _compiled_graph(formation, gains)
    if graph is None:
        return None
    n = formation.n
    inputs = _compiled_inputs(positions, velocities, masses, prev, n, graph[0].shape[0])
    field = (
        _f64(r_d, (n, 3)),
        _f64(a_d, (n, 3)),
        _f64(freestream, (n, 3)),
        _f64(flow.velocity, (n, 3)),
        _f64(flow.force, (n, 3)),
        _f64(flow.deflection, (n,)),
    )
    inside = np.ascontiguousarray(flow.inside, dtype=np.bool_)
    if inputs is None or any(a is None for a in field) or inside.ndim != 2 or len(inside) != n:
        return None
    r, v, mass, activity, release, integral = inputs
    p = gains._law_params
    ok, f_cmd, f_s, f_g, f_c, c, c_dot, edge_w, integral, act, release = blend_tail(
        r, v, mass, *field, inside, activity, release, integral, graph[0], graph[1],
        float(dt_s), p[0], p[1], float(gravity_mps2), *p[2:],
    )  # fmt: skip
    if not ok:
        return None
    return LawOutput(
        f_cmd, flow.force, f_s, f_g, f_c, r_d, v_d, a_d, flow, c, c_dot, edge_w,
        LawState(integral, act, release),
    )  # fmt: skip


def warm_up() -> None:
    """Compile (or load from numba's cache) the kernels one tick of the law, of its setpoint, of
    the obstacle tracker and of a companion's peers and detections use, on a tiny case: a
    process calls this before its real-time loop, not in its first tick."""
    from companion.guidance.reference import trajectory_from_dict

    slots = np.array([[0.0, 0.0, 0.0], [2.0, 0.0, 0.0], [0.0, 2.0, 0.0], [0.0, 0.0, 2.0]])
    formation = Formation.from_slots(slots)
    ref = trajectory_from_dict({"kind": "line", "start_m": [0, 0, 0], "velocity_mps": [1, 0, 0]})
    obstacle = ObstacleSet.spheres([[3.0, 0.0, 0.0]], [[-1.0, 0.0, 0.0]], 0.5)
    out = formation_command(ref(0.0), slots, np.zeros((4, 3)), np.ones(4), formation, obstacle,
                            LawGains(), 9.81, None, 0.02)  # fmt: skip
    # the stage-by-stage path too, which an ellipsoid takes (and the sphere kernel alone)
    ellipsoid = ObstacleSet.ellipsoids([[3.0, 0.0, 0.0]], [[-1.0, 0.0, 0.0]], [[1.0, 0.5, 0.5]])
    formation_command(ref(0.0), slots, np.zeros((4, 3)), np.ones(4), formation, ellipsoid,
                      LawGains(), 9.81, None, 0.02)  # fmt: skip
    induced_velocity(slots, np.zeros((4, 3)), None, obstacle)
    from companion.guidance.setpoints import SetpointMapping, SetpointShaper

    SetpointShaper(SetpointMapping()).setpoints(out.f_cmd[:1], slots[:1], slots[:1], 0.0, 1.0, 10.0)
    from companion.guidance.tracking import ObstacleTracker

    tracker = ObstacleTracker()
    for t in (0.0, 0.05):
        tracker.update(t, slots[:2], ids=[0, 0], semi_axes=np.ones((2, 3)),
                       velocities=np.zeros((2, 3)), now=t)  # fmt: skip
    # and the companion's: its peers flown forward, its detections screened and merged
    from companion.guidance.kernels import extrapolate_rows, screen_merge

    extrapolate_rows(np.zeros((2, 10)), 1.0, 0.0, 0.6, 7.0)
    screen_merge(slots, slots, np.arange(4), np.ones((4, 3)), np.tile([1.0, 0, 0, 0], (4, 1)),
                 10.0, 3.0, 20.0, 0.5)  # fmt: skip
