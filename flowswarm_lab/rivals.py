"""The rival avoidance laws the campaign compares with the flow field, behind the guidance core's
interface (:func:`companion.guidance.avoidance.avoidance_field`, which they join with
:func:`~companion.guidance.avoidance.register_law` when this module is imported):

* ``"apf"``: Khatib's artificial potential field as a velocity (:func:`apf_field`);
* ``"orca"``: ORCA in 3-D through RVO2-3D (``rvo23d``), obstacles as pinned agents
  (:func:`orca_field`);
* ``"cbf"``: control-barrier-function safety filter, one stacked OSQP solve (:func:`cbf_field`).

Common conventions of the rivals:

* gains: :class:`~companion.guidance.flow.FlowGains` gives ``k_h``, ``buffer_m`` (``eps``) and the
  sensing cylinder; the rivals' own parameters are in :class:`RivalParams`;
* sensing gate: the flow's (obstacle's physical bounding sphere, radius ``b`` = largest semi-axis,
  entering the vehicle's vertical cylinder: ``hypot(dx, dy) - b <= sensing_radius_m`` and
  ``|dz| - b <= sensing_half_height_m``), overridden when the vehicle is inside the buffered body;
  unlike the flow there is no "closing" (``r_col < 0``) gate: the rivals are defined without it;
* ``inside`` (N, M): the flow's test (sphere: ``|d| < b + eps``; ellipsoid: ``sum(x_k^2 /
  (a_k + eps)^2) < 1`` in the body frame);
* ``order`` (N, M): ``arange(M)`` for every vehicle (the rivals are not sequential);
* ``active`` (N, M): obstacle ``j`` influenced vehicle ``i`` (per law: see each function).

Pure: no I/O, no clocks (the ORCA simulator is built and dropped inside each call); ENU, SI.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np
import osqp
import rvo23d
import scipy.sparse as sp

from companion.guidance.avoidance import avoidance_result, no_avoidance, register_law
from companion.guidance.flow import FlowGains, FlowResult, ObstacleSet

__all__ = ["RivalParams", "apf_field", "cbf_field", "orca_field"]

_TINY = 1e-12  # |grad| below which a point counts as "at the centre" (normal: +z, as in flow)
_UP = np.array([0.0, 0.0, 1.0])
_UP.setflags(write=False)
_SAFE_SLACK = 1e-10  # m/s: a barrier row that v_inf violates by less counts as satisfied


@dataclass(frozen=True)
class RivalParams:
    """Parameters of the rival laws (SI). Defaults chosen for the companion's regime: cruise
    1-1.8 m/s, obstacles 0-3 m/s (configs/campaign.yaml), ``R_d`` 0.5-2 m plus ``eps`` = 1 m,
    sensing 10 m.

    Shared:

    * ``max_speed_mps``: speed bound of every rival (APF repulsion cap and ORCA ``maxSpeed``, on
      the norm; CBF box half-width, per component). 5 m/s: above the fastest obstacle (3 m/s) so
      that backing away from one is feasible, about 3x the cruise speed, well inside a quadrotor's
      envelope (PX4's default MPC_XY_VEL_MAX is 12 m/s). Each vehicle's bound is widened to
      contain its own freestream, so that no rival alters a command only because it is fast.

    APF (Khatib):

    * ``apf_gain`` (``k_rep``, m^4/s): 0.25 gives 1.67 m/s of repulsion at 0.5 m of the buffered
      surface (about the cruise speed: the stall point of a head-on approach, still outside the
      physical body since ``eps`` = 1 m) and 0.17 m/s at 1 m;
    * ``apf_influence_m`` (``rho0``, m): 3 m, about where the flow's doublet has decayed to a few
      per cent (``R^3 / (2 r^3)`` = 3 % at 3 m of a 2 m buffered sphere).

    ORCA (RVO2-3D):

    * ``orca_time_step_s``: 0.05 s, the sensing period (20 Hz). ORCA uses it only when already in
      collision (it then asks to be out within one step); the law is stateless, so it is not the
      integration step of anything;
    * ``orca_time_horizon_s``: 3 s; at 1.5 m/s closing that is ~4.5 m of look-ahead, comparable to
      the distance over which the flow deflects;
    * ``vehicle_radius_m``: 0.5 m, an X500 with propellers (~0.42 m) plus margin. The vehicle's
      keep-out from an obstacle is ``b + eps`` like every law's (the obstacle agent gets
      ``b + eps - vehicle_radius_m``, as ORCA sums radii), from
      another vehicle ``2 vehicle_radius_m`` = 1 m (the tightest slot spacing is 2.7 m);
    * ``orca_vehicles_as_agents``: True (ORCA's nature): vehicles avoid each other too, in one
      shared simulator. False: one simulator per vehicle with only its own obstacles;
    * ``orca_tie_break_rad``: 2e-3 rad. RVO2-3D has a numerical hole: when the relative velocity
      is exactly along the line of centres (head-on), every point of the VO cone is nearest, its
      code divides 0 by 0 (float32), the ORCA plane gets a NaN normal and is silently DROPPED: the
      vehicle flies on into the obstacle. Measured: it happens for misalignments up to ~3e-4 rad.
      So a vehicle aligned within half this angle with another agent is shifted, inside the
      simulator only, sideways by this angle times the distance (about 1-2 cm), to the right of
      the relative velocity (``w x z``). This is not ORCA's failure but the library's; 0 disables.

    CBF:

    * ``cbf_alpha`` (1/s): class-K gain of ``dh/dt >= -alpha h``; near the surface of a sphere it
      limits the approach speed to ``alpha`` times the clearance to the buffered surface: 1/s
      starts braking a 1.5 m/s head-on approach at ~2.4 m of a 2 m buffered sphere;
    * ``cbf_tolerance``: OSQP ``eps_abs`` = ``eps_rel``; with polishing the constraints hold to
      ~1e-9 m/s; ``cbf_max_iter``: OSQP iteration cap;
    * ``cbf_slack_weight`` (per m/s of violation): L1 weight of the relaxed QP used only when the
      hard one is infeasible (see :func:`cbf_field`).
    """

    max_speed_mps: float = 5.0
    apf_gain: float = 0.25
    apf_influence_m: float = 3.0
    orca_time_step_s: float = 0.05
    orca_time_horizon_s: float = 3.0
    vehicle_radius_m: float = 0.5
    orca_vehicles_as_agents: bool = True
    orca_tie_break_rad: float = 2e-3
    cbf_alpha: float = 1.0
    cbf_tolerance: float = 1e-9
    cbf_max_iter: int = 20000
    cbf_slack_weight: float = 1e3

    def __post_init__(self) -> None:
        for f in fields(self):
            val = getattr(self, f.name)
            if f.name == "orca_vehicles_as_agents":
                continue
            ok = val >= 0.0 if f.name in ("orca_tie_break_rad", "vehicle_radius_m") else val > 0.0
            if not ok:  # also catches NaN
                raise ValueError(f"RivalParams.{f.name} out of range: {val!r}")



@dataclass(frozen=True, eq=False)
class _Geometry:
    """Vehicle-obstacle geometry, (N, M[, 3]).

    ``q = d^T A d`` with ``A = Rot diag(1 / a^2) Rot^T`` (``a`` = semi-axes + eps; spheres:
    ``a = b + eps``), so ``q = 1`` on the buffered surface; ``grad = 2 A d`` (its gradient).
    """

    d: np.ndarray
    q: np.ndarray
    grad: np.ndarray
    sensed: np.ndarray
    inside: np.ndarray


def _geometry(p: np.ndarray, obstacles: ObstacleSet, g: FlowGains) -> _Geometry:
    eps = g.buffer_m
    d = p[:, None, :] - obstacles.position[None, :, :]
    bound = obstacles.bounding_radius
    sensed = np.hypot(d[..., 0], d[..., 1]) - bound <= g.sensing_radius_m
    sensed &= np.abs(d[..., 2]) - bound <= g.sensing_half_height_m
    sph = obstacles.is_sphere
    axes = np.where(sph[:, None], (bound + eps)[:, None], obstacles.semi_axes + eps)  # (M, 3)
    rot = np.where(sph[:, None, None], np.eye(3), obstacles.rotation)
    x = np.einsum("mji,nmj->nmi", rot, d)  # body frame: Rot^T d
    q = np.square(x / axes).sum(axis=-1)
    grad = 2.0 * np.einsum("mij,nmj->nmi", rot, x / np.square(axes))
    # The flow's inside test, bit for bit: spheres on |d|^2, ellipsoids on the body-frame sum.
    inside = np.where(sph, np.einsum("nmk,nmk->nm", d, d) < np.square(bound + eps), q < 1.0)
    return _Geometry(d=d, q=q, grad=grad, sensed=sensed, inside=inside)


def _unit_normal(grad: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(grad / |grad|, |grad|)``; ``+z`` where ``|grad| <= _TINY`` (at the centre)."""
    gn = np.sqrt(np.einsum("...k,...k->...", grad, grad))
    centre = gn <= _TINY
    n = grad / np.where(centre, 1.0, gn)[..., None]
    if centre.any():
        n[centre] = _UP
    return n, gn


def _speed_bounds(vinf: np.ndarray, prm: RivalParams) -> np.ndarray:
    """(N,) per-vehicle speed bound: ``max_speed_mps``, widened to contain the freestream."""
    return np.maximum(prm.max_speed_mps, np.sqrt(np.einsum("ij,ij->i", vinf, vinf)))


# ------------------------------------------------------------------------------------------------
# APF
# ------------------------------------------------------------------------------------------------


def apf_field(
    p: np.ndarray,
    vi: np.ndarray,
    vinf: np.ndarray,
    obstacles: ObstacleSet,
    g: FlowGains,
    prm: RivalParams,
) -> FlowResult:
    """Khatib's artificial potential field, as a velocity command.

    ``U_rep = k_rep / 2 (1/rho - 1/rho0)^2`` for ``rho < rho0``; its negative gradient, used as a
    velocity::

        v_h = v_inf + sat( sum_j  k_rep (1/rho_j - 1/rho0) / rho_j^2 * grad(rho_j) )

    over the obstacles ``j`` that pass the sensing gate (or contain the vehicle) and have
    ``rho_j < rho0``. ``k_rep = apf_gain``, ``rho0 = apf_influence_m``; ``sat`` caps each term and
    then the sum at ``max_speed_mps`` (per-vehicle bound, widened to ``|v_inf|``).

    ``rho`` is the distance to the BUFFERED surface (semi-axes + eps), by the first-order
    (Sampson) approximation of the level set ``s = sqrt(q) = 1`` (``q`` of :class:`_Geometry`)::

        rho = (s - 1) / |grad s|,   grad(rho) ~ n = grad s / |grad s|   (outward normal)

    exact for spheres (``rho = |d| - R``, ``n = d / |d|``) and exact to first order at the surface
    of an ellipsoid (where it matters); far away it tends to ``|d|`` minus an effective radius.
    Inside or on the body (``rho <= 0``): the capped push ``max_speed_mps * n``; at the centre
    ``n = +z`` (as the flow's escape).

    The obstacles' velocities are ignored (classical APF is position-only).
    ``active``: the obstacle's term is non-zero (gated and ``rho < rho0``).

    Known failure, kept on purpose: the repulsion is along the normal, so an obstacle dead ahead on
    the line of travel gives a repulsion anti-parallel to ``v_inf`` with no lateral component; the
    vehicle decelerates and stalls where the repulsion equals ``|v_inf|`` (``rho`` ~ 0.5 m with the
    defaults at 1.5 m/s). There is no symmetry breaking.
    """
    n_veh, m_obs = p.shape[0], len(obstacles)
    if m_obs == 0 or n_veh == 0:
        return no_avoidance(p, vi, vinf, m_obs, g.k_h)
    geo = _geometry(p, obstacles, g)
    normal, gn = _unit_normal(geo.grad)
    s = np.sqrt(geo.q)
    with np.errstate(divide="ignore", invalid="ignore"):
        rho = np.where(gn > _TINY, 2.0 * s * (s - 1.0) / gn, -np.inf)  # |grad s| = |grad q|/(2s)
        mag = prm.apf_gain * (1.0 / rho - 1.0 / prm.apf_influence_m) / np.square(rho)
    cap = _speed_bounds(vinf, prm)[:, None]
    mag = np.where(rho > 0.0, np.minimum(mag, cap), cap)
    active = (geo.sensed | geo.inside) & (rho < prm.apf_influence_m)
    mag = np.where(active, mag, 0.0)
    rep = np.einsum("nm,nmk->nk", mag, normal)
    norm = np.sqrt(np.einsum("nk,nk->n", rep, rep))
    scale = np.minimum(1.0, cap[:, 0] / np.maximum(norm, 1e-300))
    v = vinf + rep * scale[:, None]
    return avoidance_result(v, vi, vinf, active, geo.inside, g.k_h)


# ------------------------------------------------------------------------------------------------
# ORCA
# ------------------------------------------------------------------------------------------------


def _tie_break_shift(
    pos: np.ndarray, vel: np.ndarray, n_veh: int, reach: float, angle: float
) -> np.ndarray:
    """(N, 3) shift of each vehicle that is aligned (within ``angle / 2``) with another agent.

    ``pos``/``vel`` (K, 3) are all agents (vehicles first). For a vehicle ``i`` and an agent ``k``
    in reach with ``w = v_i - v_k`` closing along ``p_k - p_i``: shift by ``angle |p_k - p_i|``
    along ``unit(w x z)`` (``w x x`` when ``w`` is vertical), for the first such ``k``.
    """
    rel_p = pos[None, :, :] - pos[:n_veh, None, :]  # (N, K, 3)
    rel_v = vel[:n_veh, None, :] - vel[None, :, :]
    pp = np.einsum("nkc,nkc->nk", rel_p, rel_p)
    vv = np.einsum("nkc,nkc->nk", rel_v, rel_v)
    pv = np.einsum("nkc,nkc->nk", rel_p, rel_v)
    cr = np.cross(rel_p, rel_v)
    cc = np.einsum("nkc,nkc->nk", cr, cr)
    aligned = (pv > 0.0) & (vv > 1e-12) & (pp > 0.0) & (pp < reach**2)
    aligned &= cc <= (0.5 * angle) ** 2 * pp * vv
    shift = np.zeros((n_veh, 3))
    rows = np.flatnonzero(aligned.any(axis=1))
    if rows.size == 0:
        return shift
    k = aligned[rows].argmax(axis=1)
    w = rel_v[rows, k]
    side = np.cross(w, _UP)
    vertical = np.einsum("nc,nc->n", side, side) < 1e-12 * vv[rows, k]
    side[vertical] = np.cross(w[vertical], [1.0, 0.0, 0.0])
    side /= np.linalg.norm(side, axis=1)[:, None]
    shift[rows] = angle * np.sqrt(pp[rows, k])[:, None] * side
    return shift


def _orca_solve(
    veh_pos: np.ndarray,
    veh_vel: np.ndarray,
    veh_pref: np.ndarray,
    veh_vmax: np.ndarray,
    obs_pos: np.ndarray,
    obs_vel: np.ndarray,
    obs_radius: np.ndarray,
    neighbor_dist: float,
    prm: RivalParams,
) -> np.ndarray:
    """New velocities (n, 3) of the vehicles after one ``doStep`` of a fresh RVO2-3D simulator."""
    n, m = veh_pos.shape[0], obs_pos.shape[0]
    origin = veh_pos.mean(axis=0)  # RVO2-3D is float32: work near the origin
    pos = np.concatenate([veh_pos, obs_pos]) - origin
    vel = np.concatenate([veh_vel, obs_vel])
    if prm.orca_tie_break_rad > 0.0:
        pos[:n] += _tie_break_shift(pos, vel, n, neighbor_dist, prm.orca_tie_break_rad)
    tau, r_v = prm.orca_time_horizon_s, prm.vehicle_radius_m
    max_nb = max(n - 1 + m, 1)
    sim = rvo23d.PyRVOSimulator(
        prm.orca_time_step_s, neighbor_dist, max_nb, tau, r_v, prm.max_speed_mps, (0.0, 0.0, 0.0)
    )
    pl, vl, prefl = pos.tolist(), vel.tolist(), veh_pref.tolist()
    for i in range(n):
        a = sim.addAgent(
            tuple(pl[i]), neighbor_dist, max_nb, tau, r_v, float(veh_vmax[i]), tuple(vl[i])
        )
        sim.setAgentPrefVelocity(a, tuple(prefl[i]))
    obs_speed = np.sqrt(np.einsum("mc,mc->m", obs_vel, obs_vel)) + prm.max_speed_mps
    for j in range(m):
        # Pinned: no neighbours, so its new velocity is its preferred one, its own velocity.
        a = sim.addAgent(
            tuple(pl[n + j]),
            0.0,
            0,
            tau,
            float(obs_radius[j]),
            float(obs_speed[j]),
            tuple(vl[n + j]),
        )
        sim.setAgentPrefVelocity(a, tuple(vl[n + j]))
    sim.doStep()
    return np.array([sim.getAgentVelocity(i) for i in range(n)], dtype=float).reshape(n, 3)


def _orca_obstacles(
    p: np.ndarray, obstacles: ObstacleSet, g: FlowGains, prm: RivalParams
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``(relevant, inside, r_obs, r2)``: per pair (N, M) whether the obstacle is gated in (sensed
    or containing the vehicle) and whether it contains the vehicle, each obstacle agent's radius
    (M,) and the squared vehicle-obstacle centre distances (N, M)."""
    n_veh = p.shape[0]
    if not len(obstacles):
        relevant = inside = np.zeros((n_veh, 0), dtype=bool)
        return relevant, inside, np.zeros(0), np.zeros((n_veh, 0))
    geo = _geometry(p, obstacles, g)
    # The same keep-out as the other laws (b + eps from the vehicle's centre): ORCA adds the
    # vehicle's own radius to the obstacle agent's, so the agent gets b + eps - r_v.
    r_obs = np.maximum(obstacles.bounding_radius + g.buffer_m - prm.vehicle_radius_m, 1e-3)
    r2 = np.einsum("nmk,nmk->nm", geo.d, geo.d)
    return geo.sensed | geo.inside, geo.inside, r_obs, r2


def _orca_velocities(
    p: np.ndarray,
    vi: np.ndarray,
    vinf: np.ndarray,
    vmax: np.ndarray,
    obstacles: ObstacleSet,
    relevant: np.ndarray,
    r_obs: np.ndarray,
    r2: np.ndarray,
    g: FlowGains,
    prm: RivalParams,
) -> tuple[np.ndarray, np.ndarray]:
    """``(v, active)``: the vehicles' new velocities (N, 3), from one shared simulator holding
    every relevant obstacle (``orca_vehicles_as_agents``) or from one simulator per vehicle holding
    its own, and which obstacles acted on which vehicle (N, M)."""
    active = np.zeros(relevant.shape, dtype=bool)

    def solve(rows: slice, cols: np.ndarray) -> np.ndarray:
        nd = g.sensing_radius_m + (float(r_obs[cols].max()) if cols.size else 0.0)
        v = _orca_solve(
            p[rows],
            vi[rows],
            vinf[rows],
            vmax[rows],
            obstacles.position[cols],
            obstacles.velocity[cols],
            r_obs[cols],
            nd,
            prm,
        )
        active[rows, cols] = r2[rows, cols] < nd**2
        return v

    if prm.orca_vehicles_as_agents:
        return solve(slice(None), np.flatnonzero(relevant.any(axis=0))), active
    v = np.empty_like(vinf)
    for i in range(p.shape[0]):
        v[i] = solve(slice(i, i + 1), np.flatnonzero(relevant[i]))[0]
    return v, active


def orca_field(
    p: np.ndarray,
    vi: np.ndarray,
    vinf: np.ndarray,
    obstacles: ObstacleSet,
    g: FlowGains,
    prm: RivalParams,
) -> FlowResult:
    """ORCA (van den Berg et al., "Reciprocal n-body collision avoidance", 2011) in 3-D, through
    the RVO2-3D library (``rvo23d.PyRVOSimulator``), stateless: one fresh simulator per call.

    Agents:

    * each vehicle: position ``r_i``, CURRENT velocity ``v_i`` (ORCA's planes are built from the
      current velocities), preferred velocity ``v_inf``, radius ``vehicle_radius_m``, maxSpeed
      ``max_speed_mps`` (widened to ``|v_inf|``), time horizon ``orca_time_horizon_s``, neighbour
      distance ``sensing_radius_m + max obstacle radius`` (centre distance: RVO2's neighbour test);
    * each obstacle sensed by (or containing) some vehicle: a PINNED agent, radius
      ``b + eps - vehicle_radius_m`` (so that the summed radii give the same keep-out ``b + eps``
      from the vehicle's centre as every other law), velocity = preferred velocity = ``v_o``, no
      neighbours (so it never reacts).

    For each vehicle, every neighbour ``k`` gives ORCA's half-space of velocities::

        (v - (v_i + u/2)) . n >= 0

    where ``u`` is the smallest change of the relative velocity ``v_i - v_k`` that takes it out of
    the velocity obstacle truncated at ``tau`` (combined radius ``r_i + r_k``; in collision, at
    the time step instead), ``n`` its direction. ``v_h`` is RVO2's 3-D linear program: the velocity
    nearest ``v_inf`` in all half-spaces and the speed ball (``doStep``, read back the vehicles
    only). ``orca_time_step_s`` is the step.

    Vehicles avoid each other through ORCA (``orca_vehicles_as_agents``, default True: one shared
    simulator, ORCA's nature). Then the sensing gate is approximate: an obstacle sensed by any
    vehicle is in the simulator and acts on every vehicle within its neighbour distance. With
    False, one simulator per vehicle (a loop over vehicles) holding only the obstacles that
    vehicle senses: the gate is then exact, and vehicles ignore each other.

    ``active``: the obstacle is in the vehicle's simulator and within its neighbour distance (it
    produced an ORCA plane for that vehicle).

    Known failure, kept on purpose: reciprocity. ``u/2`` assumes the other agent takes the other
    half of the avoidance; a pinned obstacle does not, so ONE call deflects the vehicle only half
    of what is needed: held, ``v_h`` still enters the keep-out within ``tau`` (the tests show it).
    In closed loop the deficit is re-solved at each tick from the vehicle's then current velocity
    and converges geometrically (1/2 per tick). Measured in first-order point-mass runs (velocity =
    ``v_h`` or a first-order lag up to 1 s, static / oncoming / 3 m/s crossing spheres): ORCA did
    not collide and kept more clearance than the flow, helped by its 3 s horizon.
    Its under-reaction shows as intrusion into its own keep-out
    when the velocity it is given lags (slow tracking) or is the freestream itself.

    See :class:`RivalParams` for the library's exact-head-on hole and its tie-break.
    """
    n_veh, m_obs = p.shape[0], len(obstacles)
    if n_veh == 0:
        return no_avoidance(p, vi, vinf, m_obs, g.k_h)
    vmax = _speed_bounds(vinf, prm) + 1e-3  # float32 in RVO2: keep |v_inf| strictly inside
    relevant, inside, r_obs, r2 = _orca_obstacles(p, obstacles, g, prm)
    v, active = _orca_velocities(p, vi, vinf, vmax, obstacles, relevant, r_obs, r2, g, prm)
    bad = ~np.isfinite(v).all(axis=1)
    if bad.any():  # never observed; documented fallback: the preferred velocity
        v[bad] = vinf[bad]
    return avoidance_result(v, vi, vinf, active, inside.copy(), g.k_h)


# ------------------------------------------------------------------------------------------------
# CBF
# ------------------------------------------------------------------------------------------------


def _csc(rows: np.ndarray, cols: np.ndarray, vals: np.ndarray, shape: tuple[int, int]):
    """CSC matrix from (row, col, value) triplets without duplicates, built in one go."""
    order = np.lexsort((rows, cols))
    indptr = np.zeros(shape[1] + 1, dtype=np.int64)
    np.cumsum(np.bincount(cols, minlength=shape[1]), out=indptr[1:])
    return sp.csc_matrix((vals[order], rows[order], indptr), shape=shape)


def _osqp(
    P: sp.csc_matrix,
    q: np.ndarray,
    A: sp.csc_matrix,
    lo: np.ndarray,
    hi: np.ndarray,
    prm: RivalParams,
) -> tuple[np.ndarray | None, np.ndarray | None]:
    """Solve with OSQP; ``(x, y)`` or ``(None, None)`` unless solved with a finite solution."""

    solver = osqp.OSQP()
    solver.setup(
        P,
        q,
        A,
        lo,
        hi,
        verbose=False,
        eps_abs=prm.cbf_tolerance,
        eps_rel=prm.cbf_tolerance,
        max_iter=prm.cbf_max_iter,
        polishing=True,
    )
    res = solver.solve(raise_error=False)
    ok = res.info.status_val in (
        osqp.SolverStatus.OSQP_SOLVED,
        osqp.SolverStatus.OSQP_SOLVED_INACCURATE,
    )
    x, y = np.asarray(res.x, dtype=float), np.asarray(res.y, dtype=float)
    if not ok or not (np.isfinite(x).all() and np.isfinite(y).all()):
        return None, None
    return x, y


@dataclass(frozen=True, eq=False)
class _Barriers:
    """The CBF rows of the vehicles whose ``v_inf`` violates one of them (V vehicles, K rows).

    ``veh`` (V,): those vehicles; ``box`` (V,): their speed bounds. Per row ``k``: vehicle
    ``ii[k]``, obstacle ``jj[k]``, ``loc[k]`` the index of its vehicle in ``veh``, unit normal
    ``normal[k]`` (K, 3), ``gn[k] = |grad h|``, barrier ``h[k]`` and bound ``b[k]``, the row being
    ``normal[k] . v >= b[k]``.
    """

    veh: np.ndarray
    box: np.ndarray
    ii: np.ndarray
    jj: np.ndarray
    loc: np.ndarray
    normal: np.ndarray
    gn: np.ndarray
    h: np.ndarray
    b: np.ndarray


def _cbf_barriers(
    vinf: np.ndarray, obstacles: ObstacleSet, geo: _Geometry, prm: RivalParams
) -> _Barriers | None:
    """Barrier rows of every gated pair, kept for the vehicles whose ``v_inf`` violates one of
    them (None: no such vehicle). For the others ``v_inf`` is the QP's solution (it is inside the
    box by construction), so they are left out (exact, and it keeps OSQP's polish from an empty
    active set)."""
    ii, jj = np.nonzero(geo.sensed | geo.inside)
    normal, gn = _unit_normal(geo.grad[ii, jj])
    h = geo.q[ii, jj] - 1.0
    box_all = _speed_bounds(vinf, prm)
    b = np.einsum("kc,kc->k", normal, obstacles.velocity[jj])
    b -= prm.cbf_alpha * h / np.maximum(gn, _TINY)
    b = np.minimum(b, np.sqrt(3.0) * box_all[ii] + 1.0)
    viol = b - np.einsum("kc,kc->k", normal, vinf[ii])
    unsafe = np.zeros(vinf.shape[0], dtype=bool)
    unsafe[ii[viol > _SAFE_SLACK]] = True
    veh = np.flatnonzero(unsafe)
    if veh.size == 0:
        return None
    keep = unsafe[ii]
    return _Barriers(
        veh=veh,
        box=box_all[veh],
        ii=ii[keep],
        jj=jj[keep],
        loc=np.cumsum(unsafe)[ii[keep]] - 1,  # local index of each row's vehicle in veh
        normal=normal[keep],
        gn=gn[keep],
        h=h[keep],
        b=b[keep],
    )


def _cbf_layout(bar: _Barriers) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Sparse layout shared by both QPs: the velocity variables' indices (3 V; also the box
    rows'), the row and column of each barrier coefficient (rows after the box), and the box's
    per-component bound (3 V)."""
    n3 = 3 * bar.veh.size
    eye3 = np.arange(n3)
    bar_rows = n3 + np.repeat(np.arange(bar.ii.size), 3)
    bar_cols = ((3 * bar.loc)[:, None] + np.arange(3)).ravel()
    return eye3, bar_rows, bar_cols, np.repeat(bar.box, 3)


def _cbf_hard_qp(
    bar: _Barriers, vinf: np.ndarray, prm: RivalParams
) -> tuple[np.ndarray, np.ndarray] | None:
    """The hard QP, variables v (3 V): rows = box (identity), then one barrier row per pair.
    ``(v (V, 3), barrier multipliers (K,))``, or None if OSQP fails (e.g. infeasible)."""
    eye3, bar_rows, bar_cols, box3 = _cbf_layout(bar)
    n3, nk = eye3.size, bar.ii.size
    x, y = _osqp(
        _csc(eye3, eye3, np.ones(n3), (n3, n3)),
        -vinf[bar.veh].ravel(),
        _csc(
            np.concatenate([eye3, bar_rows]),
            np.concatenate([eye3, bar_cols]),
            np.concatenate([np.ones(n3), bar.normal.ravel()]),
            (n3 + nk, n3),
        ),
        np.concatenate([-box3, bar.b]),
        np.concatenate([box3, np.full(nk, np.inf)]),
        prm,
    )
    if x is None:
        return None
    return x.reshape(bar.veh.size, 3), y[n3:]


def _cbf_relaxed_qp(
    bar: _Barriers, vinf: np.ndarray, prm: RivalParams
) -> tuple[np.ndarray, np.ndarray] | None:
    """The relaxed QP, variables (v, sigma): rows = box, barrier + sigma, sigma >= 0 (L1 weight
    ``cbf_slack_weight``). ``(v (V, 3), barrier multipliers (K,))``, or None if OSQP fails."""
    eye3, bar_rows, bar_cols, box3 = _cbf_layout(bar)
    n3, nk = eye3.size, bar.ii.size
    slack = np.arange(nk)
    diag = np.arange(n3 + nk)
    x, y = _osqp(
        _csc(diag, diag, np.concatenate([np.ones(n3), np.full(nk, 1e-6)]), (n3 + nk,) * 2),
        np.concatenate([-vinf[bar.veh].ravel(), np.full(nk, prm.cbf_slack_weight)]),
        _csc(
            np.concatenate([eye3, bar_rows, n3 + slack, n3 + nk + slack]),
            np.concatenate([eye3, bar_cols, n3 + slack, n3 + slack]),
            np.concatenate([np.ones(n3), bar.normal.ravel(), np.ones(2 * nk)]),
            (n3 + 2 * nk, n3 + nk),
        ),
        np.concatenate([-box3, bar.b, np.zeros(nk)]),
        np.concatenate([box3, np.full(2 * nk, np.inf)]),
        prm,
    )
    if x is None:
        return None
    return x[:n3].reshape(bar.veh.size, 3), y[n3 : n3 + nk]


def _cbf_escape(
    bar: _Barriers, obs_velocity: np.ndarray, m_obs: int
) -> tuple[np.ndarray, np.ndarray]:
    """Escape from each vehicle's most critical barrier (smallest ``h / |grad h|``): ``v =
    clip(v_o + s_i n)``; ``(v (V, 3), multipliers (K,))``, -1 on the escaped rows, 0 elsewhere."""
    nv, nk = bar.veh.size, bar.ii.size
    key = np.full((nv, m_obs), np.inf)
    key[bar.loc, bar.jj] = bar.h / np.maximum(bar.gn, _TINY)
    crit = key.argmin(axis=1)
    k_of = np.full((nv, m_obs), -1)
    k_of[bar.loc, bar.jj] = np.arange(nk)
    kc = k_of[np.arange(nv), crit]
    vs = obs_velocity[crit] + bar.box[:, None] * bar.normal[kc]
    vs = np.clip(vs, -bar.box[:, None], bar.box[:, None])
    mult = np.zeros(nk)
    mult[kc] = -1.0
    return vs, mult


def _cbf_solve(
    bar: _Barriers, vinf: np.ndarray, obs_velocity: np.ndarray, m_obs: int, prm: RivalParams
) -> tuple[np.ndarray, np.ndarray]:
    """``(v (V, 3), barrier multipliers (K,))``: the hard QP's solution, else the relaxed QP's,
    else the escapes."""
    solved = _cbf_hard_qp(bar, vinf, prm)
    if solved is None:
        solved = _cbf_relaxed_qp(bar, vinf, prm)
    if solved is None:
        solved = _cbf_escape(bar, obs_velocity, m_obs)
    return solved


def cbf_field(
    p: np.ndarray,
    vi: np.ndarray,
    vinf: np.ndarray,
    obstacles: ObstacleSet,
    g: FlowGains,
    prm: RivalParams,
) -> FlowResult:
    """Control-barrier-function safety filter (Ames et al.), single-integrator model ``r' = v``.

    Barrier of obstacle ``j`` for vehicle ``i`` (the proper ellipsoidal one; for a sphere it is
    the usual ``|d|^2 - R^2`` divided by ``R^2``, and a positive factor changes no constraint)::

        h = d^T A d - 1,   A = Rot diag(1 / (a + eps)^2) Rot^T,   d = r_i - r_o,
        grad h = 2 A d                 (spheres: a + eps = b + eps, the flow's radius)

    Per vehicle: ``min |v - v_inf|^2`` subject to, for every obstacle that passes the sensing gate
    (or contains the vehicle)::

        grad h . (v - v_o) >= -alpha h               (alpha = cbf_alpha, 1/s)

    written with the unit normal ``n = grad h / |grad h|`` (rows of unit norm, so the residuals
    are in m/s; at the centre ``n = +z``), and the speed box ``|v_k| <= s_i`` (``s_i`` =
    ``max_speed_mps`` widened to ``|v_inf|``, so a safe ``v_inf`` is never altered). A required
    normal speed beyond the box's reach is clamped to just beyond it (still infeasible, finite).

    All vehicles whose ``v_inf`` violates one of their rows (by more than 1e-10 m/s) are stacked
    into ONE sparse block-diagonal QP, solved by one OSQP setup + solve (tolerance
    ``cbf_tolerance``, polishing on; not warm-started: the law is stateless). The others (no
    constraint, or ``v_inf`` already safe) get ``v_inf`` exactly, which is the QP's solution for
    them; leaving them out also keeps OSQP's polish from printing on an empty active set.

    Fallback (a constraint set infeasible, e.g. inside a body: the box cannot reach the required
    outward speed, or squeezed between obstacles): a second stacked QP with one slack per barrier
    row, ``min |v - v_inf|^2 + w sum sigma`` s.t. ``n . v + sigma >= b``, ``sigma >= 0`` (exact
    L1 penalty, ``w = cbf_slack_weight``): feasible vehicles keep their exact CBF solution, the
    others get the box velocity that violates their barrier conditions least (inside a single
    body: the escape along ``n`` at the speed bound). If OSQP fails again, each vehicle takes the
    escape of its most critical barrier, ``v = clip(v_o + s_i n)``. Never NaN.

    ``active``: the barrier row is binding (its OSQP multiplier is non-zero).

    Known behaviour: a head-on encounter is a stall too (the projection of ``v_inf`` on one
    half-space whose normal is anti-parallel to it is pure braking): the vehicle stops short of
    the buffered surface, safe but deadlocked.
    """
    n_veh, m_obs = p.shape[0], len(obstacles)
    if m_obs == 0 or n_veh == 0:
        return no_avoidance(p, vi, vinf, m_obs, g.k_h)
    geo = _geometry(p, obstacles, g)
    v = vinf.copy()
    active = np.zeros((n_veh, m_obs), dtype=bool)
    bar = _cbf_barriers(vinf, obstacles, geo, prm)
    if bar is None:
        return avoidance_result(v, vi, vinf, active, geo.inside, g.k_h)
    vs, mult = _cbf_solve(bar, vinf, obstacles.velocity, m_obs, prm)
    v[bar.veh] = vs
    active[bar.ii, bar.jj] = np.abs(mult) > 1e-8
    return avoidance_result(v, vi, vinf, active, geo.inside, g.k_h)




register_law("apf", apf_field, RivalParams)
register_law("orca", orca_field, RivalParams)
register_law("cbf", cbf_field, RivalParams)
