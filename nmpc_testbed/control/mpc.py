"""The paper's MPC (section II): per joint a double integrator, a tracking cost, UR5e bounds.

Cost (paper, exactly; ``x_i`` is the state predicted ``i`` steps ahead, ``r_i`` the
reference row ``i``):

    J = sum_{i=1..N} (x_i - r_i)^T Qx (x_i - r_i) + u_{i-1}^T Qu u_{i-1},
    Qx = diag(13.0, 1.8), Qu = 0.01,

subject to |u_k| <= 4 (k = 0..N-1), |q_i| <= 6 and |qd_i| <= 3.14 (i = 1..N). The six
joints are identical and decoupled, so the problem splits into six 30-variable QPs, and
each joint's QP is solved on its own: one joint's trouble never changes another's plan.

A joint whose state puts a bound out of reach (a velocity beyond 3.14 + 4 dt, or an
angle that no braking keeps within 6 rad) has no feasible QP. It gets a recovery plan:
the QP with soft state bounds under an exact L1 penalty, in its limit (violations
first: velocity, then angle; then the cost), which for this plant has a closed form
(``_active_set.c``, ``recovery_bounds``): the inputs of a prefix are those of the
extreme trajectory (decelerate at the input bound toward the velocity bound, whatever
the reference; then toward the angle bound if that too is out of reach), the rest of the
plan is the optimum under the hard bounds. It is the hard QP whenever that is feasible
(nothing is then out of reach), and no plan leaves a velocity bound by more than the
deceleration from the start leaves it. ``ControlStep.fallbacks`` names such joints.

Two backends, both built once in ``Mpc.build``:

- ``daqp`` (default): one call of the C solver (``_active_set.c``, see ``_DaqpBackend``)
  per step for all six joints. Per joint: the unconstrained optimum (the gain), which IS
  the QP optimum whenever it meets every bound (H is positive definite); else a
  primal-dual active-set method on the un-condensed QP, warm-started from the joint's
  previous active set shifted by the steps elapsed (``MpcMemory.warm``), with a dual
  active-set method (Goldfarb-Idnani) on the condensed QP for a joint it does not settle,
  and DAQP for any joint both give up on. Every answer is checked against every KKT
  condition (bounds to 1e-9 of u_max, multiplier signs) before it is returned.
- ``osqp``: per joint a sparse QP (states and inputs as variables, dynamics as
  equalities), set up once; per step only q, l, u change, warm-started from the previous
  primal/dual pair shifted in time. Polished; ``time_limit`` shares half the period out
  among the joints and ``max_iter`` is what fits in that at the iteration cost measured
  at build. OSQP's answer is accepted only after the KKT check the default backend uses
  (its active set solved exactly, every bound met to 1e-9 of u_max, every multiplier of
  the right sign): at tolerance 1e-4, and if that does not certify, once more at 1e-6
  from where it stopped; the step then returns that exact solution. A joint it cannot
  certify, or that runs out of time, falls back. OSQP's own polished inputs are kept in
  ``_OsqpBackend.raw_u`` (``benchmarks/bench_mpc.py`` measures their error).

A joint whose solve fails (a solver limit, round-off, or a state beyond any recovery)
falls back on its own: its previous plan shifted by the steps elapsed since it was
computed (padded with zeros), and when there is none or it is used up, its unconstrained
sequence clipped to the input bound. A non-finite time, state or reference gives u = 0
for every joint ("invalid-input"). ``ControlStep.status`` names the worst path taken by
any joint; ``ControlStep.fallbacks`` lists every joint off its own optimum with the path
and the reason (``base.count_fallbacks`` tallies them). Every returned input is finite
and within the bounds.

One ``Mpc`` serves any number of loops as long as they step it one at a time (the solver
workspaces are reused in place; every warm start comes from ``memory``).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np

from nmpc_testbed.control.base import DEFAULT_HORIZON, ControlStep
from nmpc_testbed.control.compensation import step_index
from nmpc_testbed.control.model import DiscreteModel, JointModel, discretize
from nmpc_testbed.core.arm import N_JOINTS

SOLVERS = ("daqp", "osqp")

# The C solver's per-joint statuses (_active_set.c): 0 unconstrained, 1 solved, plus
# these bits for a recovery plan; negative: no plan.
_RECOVERY_VELOCITY, _RECOVERY_ANGLE = 4, 8
_RECOVERY = _RECOVERY_VELOCITY | _RECOVERY_ANGLE
_KERNEL_FAILURE = {-1: "infeasible", -2: "iteration-limit", -3: "inaccurate",
                   -4: "no-recovery", -5: "uncertified"}
_NONFINITE = -6  # the joint's state or reference is not finite
# The default backend's log line of a constrained step: what the C solver did (all joints).
_DETAIL = "constrained joints=%d pdas=%d dual=%d dual joints=%d daqp=%d"
# DAQP exit flags (daqp/include/constants.h), for the reason of a failed solve.
_DAQP_EXIT = {1: "optimal", 2: "soft-optimal", -1: "infeasible", -2: "cycling",
              -3: "unbounded", -4: "iteration-limit", -5: "nonconvex",
              -6: "overdetermined-initial-active-set"}
# DAQP constraint flags: bit 0 = active, bit 1 = at the lower bound, bit 2 = immutable
# (an equality: a recovery plan's fixed inputs).
_ACTIVE_UPPER, _ACTIVE_LOWER, _EQUALITY = 1, 3, 5
_DAQP_INF = 1e30
# Bounds and multiplier signs may be met only to round-off; this is far inside the
# accuracy the inputs need (relative to u_max).
_TOL = 1e-9
# Primal-dual active-set iterations before the dual method takes over, per step of the
# horizon (see _active_set.c: from a good warm start PDAS needs one or two; past its first
# iteration it changes one row at a time, and a cold start needs a few dozen).
_PDAS_ITERATIONS_PER_STEP = 3
# The OSQP backend's share of the period for its iterations (all joints together); the
# rest is for polishing, the KKT check and the step around it.
_OSQP_BUDGET = 0.5


def _recovery_reason(status: int) -> str:
    parts = [name for bit, name in ((_RECOVERY_VELOCITY, "velocity"), (_RECOVERY_ANGLE, "angle"))
             if status & bit]
    return "+".join(parts) + " bound out of reach"


@dataclass(frozen=True, slots=True)
class MpcWeights:
    """Cost weights. Defaults are the paper's (Qx = diag(13.0, 1.8), Qu = 0.01).

    ``terminal`` (2x2), if given, weights x_N instead of Qx. The paper has none; it
    exists so a test can put the LQR cost-to-go there and compare with LQR.
    """

    q_angle: float = 13.0
    q_velocity: float = 1.8
    q_input: float = 0.01
    terminal: tuple[tuple[float, float], tuple[float, float]] | None = None


class MpcMemory(NamedTuple):
    """What one MPC step hands to the next (immutable; a tuple, not a frozen dataclass,
    because it is made every step and a tuple is made in a third of the time).

    t_s:        controller time of the step.
    u_sequence: (N, 6) the plan returned then (the fallback shifts a joint's column).
    warm:       backend warm start: for ``daqp`` (6, 3N) int32 active-set flags per
                joint (u bounds, then angle/velocity rows; DAQP's "sense": 1 at the
                upper bound, 3 at the lower); for ``osqp`` per-joint (primal, dual).
    planned:    per joint, how many leading rows of its column are a plan (fewer than N
                after a shifted fallback, 0 after the gain); None: all N.
    """

    t_s: float
    u_sequence: np.ndarray
    warm: Any = None
    planned: tuple[int, ...] | None = None


@dataclass(frozen=True, slots=True)
class UnconstrainedGain:
    """The unconstrained optimum as a linear map, per joint j:

        U_j = k_state @ x0[j] + k_reference @ r_j,   r_j = reference[1:, j, :].ravel()

    U_j = (u_0 .. u_{N-1}); r_j interleaves (angle, velocity) for steps 1..N.
    """

    k_state: np.ndarray  # (N, 2)
    k_reference: np.ndarray  # (N, 2N)

    def sequence(self, x0: np.ndarray, reference: np.ndarray) -> np.ndarray:
        """(N, 6) unconstrained optimal inputs (not clipped) for x0 (6, 2), reference (N+1, 6, 2)."""
        n = self.k_state.shape[0]
        r = np.asarray(reference, dtype=float)[1:].transpose(0, 2, 1).reshape(2 * n, N_JOINTS)
        return self.k_state @ np.asarray(x0, dtype=float).T + self.k_reference @ r


@dataclass(frozen=True, slots=True)
class CondensedQp:
    """The per-joint QP in the inputs only (identical for every joint).

    Predictions: X = phi @ x0 + gamma @ U, X = (q_1, qd_1, ..., q_N, qd_N).
    Cost, halved and up to a constant: 0.5 U^T hessian U + f^T U with
    hessian = gamma^T Qbar gamma + Qu I and f = gamma^T Qbar (phi x0 - r).
    Constraints: |U| <= u_max, |X| <= x_bound (interleaved angle/velocity bounds).
    """

    phi: np.ndarray  # (2N, 2)
    gamma: np.ndarray  # (2N, N)
    state_weight: np.ndarray  # (2N,) diagonal of Qbar, or (2N, 2N) with a terminal block
    input_weight: float
    hessian: np.ndarray  # (N, N)
    u_max: float
    x_bound: np.ndarray  # (2N,)


def _prediction_matrices(dm: DiscreteModel, horizon: int) -> tuple[np.ndarray, np.ndarray]:
    phi = np.zeros((2 * horizon, 2))
    gamma = np.zeros((2 * horizon, horizon))
    a_pow = [np.eye(2)]
    for _ in range(horizon):
        a_pow.append(dm.a @ a_pow[-1])
    b = dm.b[:, 0]
    for i in range(horizon):  # row block i holds x_{i+1}
        phi[2 * i:2 * i + 2] = a_pow[i + 1]
        for k in range(i + 1):
            gamma[2 * i:2 * i + 2, k] = a_pow[i - k] @ b
    return phi, gamma


def _check_weights(w: MpcWeights) -> None:
    for name in ("q_angle", "q_velocity", "q_input"):
        value = getattr(w, name)
        if not (math.isfinite(value) and value >= 0):
            raise ValueError(f"MpcWeights.{name} must be finite and >= 0, got {value}")
    if not w.q_input > 0:
        raise ValueError(f"MpcWeights.q_input must be > 0 (keeps the QP strictly convex), got {w.q_input}")
    if w.terminal is not None:
        t = np.asarray(w.terminal, dtype=float)
        if t.shape != (2, 2) or not np.isfinite(t).all() or not np.allclose(t, t.T):
            raise ValueError(f"MpcWeights.terminal must be a finite symmetric 2x2, got {w.terminal}")
        if np.linalg.eigvalsh(t).min() < -1e-12:
            raise ValueError(f"MpcWeights.terminal must be positive semidefinite, got {w.terminal}")


def _condense(dm: DiscreteModel, horizon: int, w: MpcWeights) -> CondensedQp:
    phi, gamma = _prediction_matrices(dm, horizon)
    diag = np.tile([w.q_angle, w.q_velocity], horizon)
    if w.terminal is None:
        state_weight = diag
        qg = diag[:, None] * gamma
    else:
        state_weight = np.diag(diag)
        state_weight[-2:, -2:] = np.asarray(w.terminal, dtype=float)
        qg = state_weight @ gamma
    hessian = gamma.T @ qg + w.q_input * np.eye(horizon)
    hessian = 0.5 * (hessian + hessian.T)
    lim = dm.limits
    x_bound = np.tile([lim.q_max_rad, lim.qd_max_rad_s], horizon)
    return CondensedQp(phi=phi, gamma=gamma, state_weight=state_weight, input_weight=w.q_input,
                       hessian=hessian, u_max=lim.u_max_rad_s2, x_bound=x_bound)


def _gain(qp: CondensedQp) -> UnconstrainedGain:
    # U* = -H^{-1} f,  f = G^T Qbar (Phi x0 - r)
    qg = (qp.state_weight @ qp.gamma if qp.state_weight.ndim == 2
          else qp.state_weight[:, None] * qp.gamma)
    k_reference = np.linalg.solve(qp.hessian, qg.T)  # H^{-1} G^T Qbar
    k_state = -k_reference @ qp.phi
    return UnconstrainedGain(k_state=k_state, k_reference=k_reference)


@dataclass(frozen=True, slots=True)
class _DataMaps:
    """Linear maps of one joint's data row

        d = (q0, qd0, r_0 angle, r_0 velocity, r_1 .. r_N (angle, velocity))

    (length 2N + 4), for DAQP's per-joint QP: its linear term and its free response."""

    f: np.ndarray  # (N, D) linear term f = G^T Qbar (Phi x0 - r)
    free: np.ndarray  # (2N, D) free response Phi x0


def _data_maps(qp: CondensedQp) -> _DataMaps:
    n = qp.hessian.shape[0]
    width = 2 * n + 4
    free = np.zeros((2 * n, width))
    free[:, :2] = qp.phi
    qg = (qp.state_weight @ qp.gamma if qp.state_weight.ndim == 2
          else qp.state_weight[:, None] * qp.gamma)
    f = np.zeros((n, width))
    f[:, :2] = qg.T @ qp.phi  # straight from the definition, not as -H U*
    f[:, 4:] = -qg.T
    return _DataMaps(f=f, free=free)


def _data_row(x0: np.ndarray, reference: np.ndarray, joint: int) -> np.ndarray:
    """Joint ``joint``'s data row (see _DataMaps)."""
    return np.concatenate([x0[joint], reference[:, joint].ravel()])


def _row_scale(qp: CondensedQp) -> np.ndarray:
    """(3N,) factors that take (U, X) to the rows z the C solver works in: U as it is, X
    scaled so that its bounds are +-u_max too."""
    n = qp.hessian.shape[0]
    return np.concatenate([np.ones(n), qp.u_max / qp.x_bound])


def _constraint_gram(qp: CondensedQp) -> np.ndarray:
    """M = A H^-1 A^T for the rows z = A U + (free response), A = scale * [I; Gamma].

    With an active set W (rows held at their bounds b_W) the equality-constrained optimum
    is z = z* - M[:, W] lambda, M[W, W] lambda = z*_W - b_W: everything the dual
    active-set method needs, in the rows' own terms."""
    n = qp.hessian.shape[0]
    a = np.vstack([np.eye(n), qp.gamma]) * _row_scale(qp)[:, None]
    h_inv = np.linalg.inv(qp.hessian)
    gram = a @ (0.5 * (h_inv + h_inv.T)) @ a.T
    return np.ascontiguousarray(0.5 * (gram + gram.T))


def _load_kernel() -> Any:
    try:
        from nmpc_testbed.control import _active_set
    except ImportError as e:  # a source tree whose C extension was never built
        raise ImportError(
            "nmpc_testbed.control._active_set (the MPC's C solver) is not built: run "
            "`make setup` (or `pip install -e .`) in the project folder") from e
    return _active_set


class _Kernel:
    """The C solver with this MPC's gain, gram matrix and plant: ``solve``, ``certify`` and
    ``bounds`` of ``_active_set.c`` (see there), for all six joints at once."""

    def __init__(self, dm: DiscreteModel, qp: CondensedQp, gain: UnconstrainedGain,
                 weights: MpcWeights, max_iterations: int, pdas_iterations: int) -> None:
        self.module = _load_kernel()
        self.n = n = qp.hessian.shape[0]
        self.gram = _constraint_gram(qp)
        self.scale = _row_scale(qp)
        self.kx_t = np.ascontiguousarray(gain.k_state.T)  # (2, N)
        self.kr_t = np.ascontiguousarray(gain.k_reference.T)  # (2N, N)
        lim = dm.limits
        self.plant = (n, dm.dt_s, lim.u_max_rad_s2, lim.q_max_rad, lim.qd_max_rad_s)
        # PDAS needs a diagonal stage cost with every weight > 0 (w_q < 0: none)
        diagonal = weights.terminal is None and weights.q_angle > 0 and weights.q_velocity > 0
        stage = ((weights.q_angle, weights.q_velocity, weights.q_input) if diagonal
                 else (-1.0, 0.0, weights.q_input))
        # the calls' fixed tail: plant, stage weights, tolerance (tail[8]), iteration limits
        self.tail = (*self.plant, *stage, _TOL * lim.u_max_rad_s2, max_iterations,
                     pdas_iterations if diagonal else 0)
        self.status = np.zeros(N_JOINTS, dtype=np.intc)  # scratch, read right after a call
        # Writable on purpose: DAQP's wrapper takes int buffers as writable memoryviews
        # (it copies them and never writes to them).
        self.empty_warm = np.zeros((N_JOINTS, 3 * n), dtype=np.intc)

    def valid_warm(self, warm: Any) -> bool:
        e = self.empty_warm
        return (isinstance(warm, np.ndarray) and warm.shape == e.shape and warm.dtype == e.dtype
                and warm.flags.c_contiguous)

    def solve(self, x0: np.ndarray, reference: np.ndarray, warm: np.ndarray, shift: int,
              certify: bool = False) -> tuple[np.ndarray, np.ndarray, list[int], tuple]:
        """(U (N, 6), new warm, per-joint status, (constrained joints, PDAS iterations, dual
        iterations, joints the dual method solved))."""
        u = np.empty((self.n, N_JOINTS))
        new_warm = np.empty_like(self.empty_warm)
        call = self.module.certify if certify else self.module.solve
        counts = call(x0, reference, self.kx_t, self.kr_t, self.gram, warm, shift, u, new_warm,
                      self.status, *self.tail)
        return u, new_warm, self.status.tolist(), counts

    def certify_joint(self, x0: np.ndarray, reference: np.ndarray, j: int,
                      flags: np.ndarray) -> tuple[np.ndarray, int]:
        """Joint j alone: the optimum of the active set ``flags`` (3N,) and its status (< 0:
        the set is not the optimum; see ``certify``)."""
        u = np.empty((self.n, 1))
        status = np.zeros(1, dtype=np.intc)
        self.module.certify(np.ascontiguousarray(x0[j:j + 1]),
                            np.ascontiguousarray(reference[:, j:j + 1]), self.kx_t, self.kr_t,
                            self.gram, np.ascontiguousarray(flags[None], dtype=np.intc), 0, u,
                            np.empty((1, 3 * self.n), dtype=np.intc), status, *self.tail)
        return u[:, 0], int(status[0])

    def bounds(self, x0: np.ndarray) -> tuple[np.ndarray, np.ndarray, list[int]]:
        """(lo, hi) (6, 3N) row bounds in the scaled rows, per joint the recovery status."""
        lo = np.empty((N_JOINTS, 3 * self.n))
        hi = np.empty((N_JOINTS, 3 * self.n))
        self.module.bounds(x0, lo, hi, self.status, *self.plant, self.tail[8])
        return lo, hi, self.status.tolist()


class _DaqpBackend:
    """Per-joint condensed QPs, solved exactly, in one call of the C solver
    (``_active_set.c``) for all six joints.

    Per joint: the unconstrained optimum (the gain) if it meets every bound; else, from the
    joint's previous active set shifted by the steps elapsed (``MpcMemory.warm``; from one
    step to the next the active set mostly stays or changes by a row or two), a
    primal-dual active-set method on the un-condensed QP (O(N) per iteration), and if that
    does not settle, a dual active-set method (Goldfarb-Idnani) on the condensed rows
    (``_constraint_gram``). Either finishes only when every KKT condition holds for its
    final set, solved afresh (bounds to 1e-9 of u_max, multiplier signs): then the result
    is THE optimum (convex QP, KKT sufficient). A joint the C solver gives up on (an
    iteration limit, a failed final check) is solved by DAQP on the same bounds,
    warm-started from the same active set; a joint DAQP fails too is reported (the caller
    falls back for it). One DAQP workspace serves every joint (their QPs differ only in f
    and the bounds).
    """

    name = "daqp"

    def __init__(self, dm: DiscreteModel, qp: CondensedQp, gain: UnconstrainedGain,
                 weights: MpcWeights, max_iterations: int | None = None,
                 pdas_iterations: int | None = None) -> None:
        import daqp

        n = qp.hessian.shape[0]
        self._n = n
        self._u_max = qp.u_max
        # Adds and drops both count; the active set holds at most N rows. Past this limit
        # (not reached by the tests' random far-off states either) DAQP takes the joint.
        self._kernel = _Kernel(
            dm, qp, gain, weights, 10 * n if max_iterations is None else max_iterations,
            _PDAS_ITERATIONS_PER_STEP * n if pdas_iterations is None else pdas_iterations)
        self.empty_warm = self._kernel.empty_warm
        self._model = daqp.Model()
        # One product per joint gives f and the free response (U rows carry none).
        maps = _data_maps(qp)
        self._f_free_t = np.ascontiguousarray(
            np.vstack([maps.f, np.zeros((n, maps.f.shape[1])), maps.free]).T)
        upper = np.concatenate([np.full(n, qp.u_max), qp.x_bound])
        flag, _ = self._model.setup(np.ascontiguousarray(qp.hessian), np.zeros(n),
                                    np.ascontiguousarray(qp.gamma), upper, -upper,
                                    np.zeros(3 * n, dtype=np.intc))
        if flag < 0:
            raise RuntimeError(f"DAQP setup failed with exit flag {flag}")
        # Tight primal tolerance: u0 must match the exact optimum to 1e-9.
        self._model.settings = {"primal_tol": 1e-10, "iter_limit": 1000}

    def solve(self, x0: np.ndarray, reference: np.ndarray, warm: Any,
              shift: int) -> tuple[np.ndarray, np.ndarray, list[int], dict[int, str] | None, str]:
        """All six joints from x0 (6, 2) and reference (N+1, 6, 2) (C-contiguous float64);
        ``warm`` is the active set of ``shift`` steps ago (< 0: none). Returns (U (N, 6),
        warm, per-joint status, {joint: reason} for the joints without a plan, or None if
        there are none, detail). A joint's column of U is undefined where it has no plan."""
        k = self._kernel
        if not k.valid_warm(warm):
            warm, shift = k.empty_warm, -1
        u, new_warm, status, counts = k.solve(x0, reference, warm, shift)
        if min(status) >= 0:
            if not counts[0]:
                return u, k.empty_warm, status, None, "unconstrained optimum"
            return u, new_warm, status, None, _DETAIL % (*counts, 0)
        if _NONFINITE in status:
            return u, new_warm, status, {j: "non-finite input" for j, s in enumerate(status)
                                         if s == _NONFINITE}, "non-finite input"
        pending = [j for j, s in enumerate(status) if s < 0]
        failed = self._daqp(u, new_warm, status, x0, reference, warm, shift, pending)
        return u, new_warm, status, failed or None, _DETAIL % (*counts, len(pending))

    def _daqp(self, u: np.ndarray, new_warm: np.ndarray, status: list[int], x0: np.ndarray,
              reference: np.ndarray, warm: np.ndarray, shift: int,
              joints: list[int]) -> dict[int, str]:
        """Solve ``joints`` with DAQP on the bounds the C solver used; fills their columns
        of u, rows of new_warm and entries of status, and returns {joint: reason} for those
        DAQP fails too."""
        n, u_max = self._n, self._u_max
        lo, hi, recovery = self._kernel.bounds(x0)
        scale = self._kernel.scale
        failed: dict[int, str] = {}
        for j in joints:
            if recovery[j] < 0:
                failed[j] = _KERNEL_FAILURE[recovery[j]]
                continue
            # f and the free response of this joint; the bounds on (U, X) in their own
            # units, the free response taken to the right-hand side
            g = _data_row(x0, reference, j) @ self._f_free_t
            f, free = g[:n], g[n:]
            upper = np.minimum(hi[j] / scale, _DAQP_INF) - free
            lower = np.maximum(lo[j] / scale, -_DAQP_INF) - free
            fixed = lo[j] == hi[j]
            sense = np.zeros(3 * n, dtype=np.intc)
            if 0 <= shift < n:  # the previous active set, shifted in time
                sense[:n - shift] = warm[j, shift:n]
                sense[n:3 * n - 2 * shift] = warm[j, n + 2 * shift:]
            sense[~(np.isfinite(lo[j]) & np.isfinite(hi[j]))] = 0  # a free row is never active
            sense[fixed] = _EQUALITY
            x, fval, flag, info = self._solve_one(f, upper, lower, sense)
            if flag != 1 and sense.any():
                # A stale active set can make the start overdetermined: retry from empty.
                sense[:] = 0
                sense[fixed] = _EQUALITY
                x, fval, flag, info = self._solve_one(f, upper, lower, sense)
            if flag != 1 or not math.isfinite(fval):
                failed[j] = f"{_KERNEL_FAILURE[status[j]]}, then daqp {_DAQP_EXIT.get(flag, flag)}"
                continue
            lam = info["lam"]
            active = new_warm[j]
            active[:] = 0
            active[lam > 0] = _ACTIVE_UPPER
            active[lam < 0] = _ACTIVE_LOWER
            # Tolerances and round-off may leave |u| a hair above the bound.
            u[:, j] = np.clip(x, -u_max, u_max)
            status[j] = 1 + (recovery[j] & _RECOVERY)
        return failed

    def _solve_one(self, f: np.ndarray, upper: np.ndarray, lower: np.ndarray,
                   sense: np.ndarray) -> tuple:
        self._model.update(f=f, bupper=upper, blower=lower, sense=sense)
        return self._model.solve()


class _OsqpBackend:
    """Per joint one sparse QP in w = (x_1, ..., x_N, u_0, ..., u_{N-1}); rows: the 2N
    dynamics equalities (the first two carry A x0), then the 3N variable bounds (the C
    solver's row bounds, recovery included). Six OSQP workspaces, set up once."""

    name = "osqp"

    def __init__(self, dm: DiscreteModel, qp: CondensedQp, gain: UnconstrainedGain,
                 weights: MpcWeights, budget_s: float) -> None:
        import osqp
        import scipy.sparse as sp

        n = qp.hessian.shape[0]
        self._n = n
        nv, nr = 3 * n, 5 * n  # variables, rows per joint
        self._nv, self._nr = nv, nr
        self._kernel = _Kernel(dm, qp, gain, weights, 0, 0)
        self.empty_warm = None
        # OSQP minimises 0.5 w^T P w + q^T w: P = 2 blockdiag(Qbar, Qu I).
        w_state = (qp.state_weight if qp.state_weight.ndim == 2 else np.diag(qp.state_weight))
        self._w_state = w_state
        p = sp.block_diag([2.0 * sp.csc_matrix(w_state), 2.0 * weights.q_input * sp.eye(n)],
                          format="csc")
        a, b = dm.a, dm.b[:, 0]
        dyn = sp.lil_matrix((2 * n, nv))
        for i in range(n):
            dyn[2 * i:2 * i + 2, 2 * i:2 * i + 2] = np.eye(2)
            if i > 0:
                dyn[2 * i:2 * i + 2, 2 * (i - 1):2 * i] = -a
            dyn[2 * i:2 * i + 2, 2 * n + i] = -b[:, None]
        a_joint = sp.vstack([dyn.tocsc(), sp.eye(nv)]).tocsc()
        self._a = a
        bounds = np.concatenate([qp.x_bound, np.full(n, qp.u_max)])
        lower = np.concatenate([np.zeros(2 * n), -bounds])
        upper = np.concatenate([np.zeros(2 * n), bounds])
        self._budget_s = budget_s
        # 1e-4: enough for its polish to find the active set (the KKT check then decides);
        # at 1e-6 most saturating steps run out of iterations before it is found
        settings = dict(verbose=False, eps_abs=1e-4, eps_rel=1e-4, polishing=True,
                        polish_refine_iter=3, check_termination=5, warm_starting=True,
                        time_limit=budget_s / N_JOINTS)
        self._solvers = []
        for _ in range(N_JOINTS):
            s = osqp.OSQP()
            s.setup(p, np.zeros(nv), a_joint, lower, upper, max_iter=1000, **settings)
            self._solvers.append(s)
        # the statuses whose iterate is worth a KKT check
        self._accepted = {int(getattr(osqp.SolverStatus, c)) for c in
                          ("OSQP_SOLVED", "OSQP_SOLVED_INACCURATE", "OSQP_MAX_ITER_REACHED",
                           "OSQP_TIME_LIMIT_REACHED")}
        self.max_iter = self._iterations_in(budget_s / N_JOINTS, p, a_joint, lower, upper)
        for s in self._solvers:
            s.update_settings(max_iter=self.max_iter)
        self.raw_u = np.full((n, N_JOINTS), np.nan)  # OSQP's own inputs of the last step

    def _iterations_in(self, budget_s: float, p: Any, a_joint: Any, lower: np.ndarray,
                       upper: np.ndarray) -> int:
        """How many iterations fit in ``budget_s``, at the cost of 200 on a saturating
        problem (a 5 rad step) with termination checks off: the quickest of five runs, so
        that a busy machine at build time does not shrink the limit."""
        import osqp

        probe = osqp.OSQP()
        probe.setup(p, np.zeros(self._nv), a_joint, lower, upper, verbose=False,
                    max_iter=200, check_termination=0, polishing=False, adaptive_rho=False)
        q = np.zeros(self._nv)
        q[:2 * self._n:2] = -2.0 * self._w_state.diagonal()[::2] * 5.0
        probe.update(q=q)
        runs = []
        for _ in range(5):
            probe.warm_start(x=np.zeros(self._nv), y=np.zeros(a_joint.shape[0]))
            runs.append(probe.solve(raise_error=False).info.solve_time / 200)
        return max(50, int(budget_s / max(min(runs), 1e-7)))

    def solve(self, x0: np.ndarray, reference: np.ndarray, warm: Any,
              shift: int) -> tuple[np.ndarray, Any, list[int], dict[int, str] | None, str]:
        """As ``_DaqpBackend.solve``; ``warm`` is (primal (6, 3N), dual (6, 5N))."""
        deadline = time.perf_counter() + self._budget_s
        n, nv, nr = self._n, self._nv, self._nr
        kernel = self._kernel
        x_warm, y_warm = self._shifted(warm, shift)
        finite = np.isfinite(x0).all(axis=1) & np.isfinite(reference).all(axis=(0, 2))
        if not finite.all():
            bad = {j: "non-finite input" for j in range(N_JOINTS) if not finite[j]}
            return (np.zeros((n, N_JOINTS)), (x_warm, y_warm),
                    [_NONFINITE if j in bad else 0 for j in range(N_JOINTS)], bad,
                    "non-finite input")
        lo, hi, recovery = kernel.bounds(x0)
        scale = kernel.scale
        r = reference[1:].transpose(1, 0, 2).reshape(N_JOINTS, 2 * n)
        q_all = np.zeros((N_JOINTS, nv))
        q_all[:, :2 * n] = -2.0 * (r @ self._w_state)  # Qbar is symmetric
        ax0 = x0 @ self._a.T
        u = np.zeros((n, N_JOINTS))
        status = [0] * N_JOINTS
        failed: dict[int, str] = {}
        new_x = np.zeros((N_JOINTS, nv))
        new_y = np.zeros((N_JOINTS, nr))
        self.raw_u[:] = np.nan
        iterations = 0
        texts = ["not run"] * N_JOINTS
        for j, s in enumerate(self._solvers):
            if recovery[j] < 0:
                failed[j] = _KERNEL_FAILURE[recovery[j]]
                continue
            lower = np.concatenate([np.zeros(2 * n), lo[j, n:] / scale[n:], lo[j, :n]])
            upper = np.concatenate([np.zeros(2 * n), hi[j, n:] / scale[n:], hi[j, :n]])
            lower[:2] = upper[:2] = ax0[j]
            s.update(q=q_all[j], l=np.maximum(lower, -1e30), u=np.minimum(upper, 1e30))
            x_start, y_start = x_warm[j], y_warm[j]
            # at 1e-4 first; if OSQP's answer does not certify and time is left, once more
            # at 1e-6 from where it stopped
            for eps in (1e-4, 1e-6):
                left = deadline - time.perf_counter()
                if left <= 0:
                    failed[j] = (f"uncertified (osqp {texts[j]}), no time left" if eps < 1e-4
                                 else "osqp time-limit (no time left for this joint)")
                    break
                s.update_settings(time_limit=left / (N_JOINTS - j), eps_abs=eps, eps_rel=eps)
                s.warm_start(x=x_start, y=y_start)
                res = s.solve(raise_error=False)
                info = res.info
                iterations += info.iter
                texts[j] = info.status
                if info.status_val not in self._accepted or not np.isfinite(res.x).all():
                    failed[j] = f"osqp {info.status}"
                    break
                x_start, y_start = res.x, res.y
                new_x[j], new_y[j] = res.x, res.y
                self.raw_u[:, j] = res.x[2 * n:]
                # its active set: from the duals; failing that, the bounds the primal is at
                for flags in (self._active_set(res.y[2 * n:], info.status_polish == 1),
                              self._at_bounds(res.x, lower[2 * n:], upper[2 * n:])):
                    u_j, st = kernel.certify_joint(x0, reference, j, flags)
                    if st >= 0:
                        break
                if st >= 0:
                    u[:, j], status[j] = u_j, st
                    failed.pop(j, None)
                    break
                failed[j] = f"uncertified (osqp {info.status})"
            s.update_settings(eps_abs=1e-4, eps_rel=1e-4)
            if j in failed:
                status[j] = -1
        detail = (f"osqp iterations={iterations} certified={N_JOINTS - len(failed)} "
                  f"statuses={','.join(sorted(set(texts)))}")
        return u, (new_x, new_y), status, failed or None, detail

    def _active_set(self, y_bounds: np.ndarray, polished: bool) -> np.ndarray:
        """OSQP's active set from the duals of its bound rows (X rows, then U rows), in the C
        solver's row order (U, then X). Polished: exactly the nonzero duals; else those
        above 1e-7 of the largest."""
        n = self._n
        cut = 0.0 if polished else 1e-7 * max(1.0, float(np.abs(y_bounds).max()))
        y = np.concatenate([y_bounds[2 * n:], y_bounds[:2 * n]])
        flags = np.zeros(3 * n, dtype=np.intc)
        flags[y > cut] = _ACTIVE_UPPER
        flags[y < -cut] = _ACTIVE_LOWER
        return flags

    def _at_bounds(self, x: np.ndarray, lower: np.ndarray, upper: np.ndarray) -> np.ndarray:
        """The bounds OSQP's primal (X, then U) is within 1e-5 of, in the C solver's row
        order (U, then X)."""
        n = self._n
        xk = np.concatenate([x[2 * n:], x[:2 * n]])
        lo = np.concatenate([lower[2 * n:], lower[:2 * n]])
        hi = np.concatenate([upper[2 * n:], upper[:2 * n]])
        flags = np.zeros(3 * n, dtype=np.intc)
        flags[xk >= hi - 1e-5] = _ACTIVE_UPPER
        flags[xk <= lo + 1e-5] = _ACTIVE_LOWER
        return flags

    def _shifted(self, warm: Any, shift: int) -> tuple[np.ndarray, np.ndarray]:
        """The previous primal/dual pair moved ``shift`` steps on (the tail repeats the
        last step), or zeros."""
        n, nv, nr = self._n, self._nv, self._nr
        if not (isinstance(warm, tuple) and len(warm) == 2 and warm[0].shape == (N_JOINTS, nv)
                and warm[1].shape == (N_JOINTS, nr) and 0 <= shift < n):
            return np.zeros((N_JOINTS, nv)), np.zeros((N_JOINTS, nr))
        x, y = warm
        if shift == 0:
            return x, y

        def move(block: np.ndarray, width: int) -> np.ndarray:
            b = block.reshape(N_JOINTS, n, width)
            out = np.concatenate([b[:, shift:], np.repeat(b[:, -1:], shift, axis=1)], axis=1)
            return out.reshape(N_JOINTS, n * width)

        # per joint: states (n x 2), inputs (n); duals: dynamics (n x 2), states (n x 2),
        # inputs (n)
        xs = np.concatenate([move(x[:, :2 * n], 2), move(x[:, 2 * n:], 1)], axis=1)
        ys = np.concatenate([move(y[:, :2 * n], 2), move(y[:, 2 * n:4 * n], 2),
                             move(y[:, 4 * n:], 1)], axis=1)
        return xs, ys


class Mpc:
    """The paper's MPC for six joints. Make one with ``Mpc.build``; then call ``step``."""

    __slots__ = ("name", "horizon", "dt_s", "solver", "weights", "model", "qp", "gain",
                 "_backend", "_zero_seq")

    def __init__(self, *, horizon: int, dt_s: float, solver: str, weights: MpcWeights,
                 model: DiscreteModel, qp: CondensedQp, gain: UnconstrainedGain,
                 backend: Any) -> None:
        self.name = "mpc"
        self.horizon = horizon
        self.dt_s = dt_s
        self.solver = solver
        self.weights = weights
        self.model = model
        self.qp = qp
        self.gain = gain
        self._backend = backend
        self._zero_seq = np.zeros((horizon, N_JOINTS))
        self._zero_seq.flags.writeable = False

    @classmethod
    def build(cls, model: JointModel, dt_s: float, horizon: int = DEFAULT_HORIZON,
              weights: MpcWeights | None = None, solver: str = "daqp") -> Mpc:
        """Build every matrix and the solver workspace once."""
        if solver not in SOLVERS:
            raise ValueError(f"solver must be one of {', '.join(SOLVERS)}, got {solver!r}")
        if not (isinstance(horizon, int) and 1 <= horizon <= 500):
            raise ValueError(f"horizon must be an integer in 1..500, got {horizon!r}")
        if not (math.isfinite(dt_s) and dt_s > 0):
            raise ValueError(f"dt_s must be finite and > 0, got {dt_s}")
        weights = MpcWeights() if weights is None else weights
        _check_weights(weights)
        dm = discretize(model, dt_s)
        qp = _condense(dm, horizon, weights)
        gain = _gain(qp)
        backend = (_DaqpBackend(dm, qp, gain, weights) if solver == "daqp"
                   else _OsqpBackend(dm, qp, gain, weights, _OSQP_BUDGET * dt_s))
        return cls(horizon=horizon, dt_s=dt_s, solver=solver, weights=weights, model=dm,
                   qp=qp, gain=gain, backend=backend)

    def unconstrained(self, x0: np.ndarray, reference: np.ndarray) -> np.ndarray:
        """(N, 6) unconstrained optimal inputs (ignoring every bound)."""
        return self.gain.sequence(x0, reference)

    def predict(self, x0: np.ndarray, u_sequence: np.ndarray) -> np.ndarray:
        """(N, 6, 2) states at steps 1..N from x0 (6, 2) under u_sequence (N, 6)."""
        x = self.qp.phi @ np.asarray(x0, dtype=float).T + self.qp.gamma @ np.asarray(u_sequence)
        return x.reshape(self.horizon, 2, N_JOINTS).transpose(0, 2, 1)

    def step(self, t_s: float, x0: np.ndarray, reference: np.ndarray, memory: Any) -> ControlStep:
        """One MPC step. x0 (6, 2) per joint (angle, velocity); reference (N+1, 6, 2).

        Raises ValueError only for wrong array shapes (a programming error); bad numbers
        and failed solves give a defined output and a status instead.
        """
        start = time.perf_counter()
        n = self.horizon
        x0 = np.asarray(x0, dtype=float)
        reference = np.asarray(reference, dtype=float)
        if x0.shape != (N_JOINTS, 2):
            raise ValueError(f"x0 must have shape (6, 2), got {x0.shape}")
        if reference.shape != (n + 1, N_JOINTS, 2):
            raise ValueError(f"reference must have shape ({n + 1}, 6, 2), got {reference.shape}")
        if not x0.flags.c_contiguous:
            x0 = np.ascontiguousarray(x0)
        if not reference.flags.c_contiguous:
            reference = np.ascontiguousarray(reference)
        if not isinstance(memory, MpcMemory) or memory.u_sequence.shape != (n, N_JOINTS):
            memory = None
        if not math.isfinite(t_s):
            return self._invalid(range(N_JOINTS), "non-finite time", start, memory)
        shift = (step_index(t_s, memory.t_s, self.dt_s)
                 if memory is not None and math.isfinite(memory.t_s) else -2)
        if shift < -1:
            # none, or from more than a step after this one (time set back, another
            # loop's): its active set says nothing of this state's
            warm, shift = None, -1
        else:
            warm, shift = memory.warm, max(0, shift)
        u, warm, status, failed, detail = self._backend.solve(x0, reference, warm, shift)
        if failed is None and max(status) <= 1:
            return self._optimal(t_s, u, warm, start, detail)
        if _NONFINITE in status:
            return self._invalid([j for j, s in enumerate(status) if s == _NONFINITE],
                                 "non-finite state or reference", start, memory)
        return self._mixed(t_s, x0, reference, u, warm, status, failed or {}, memory, start,
                           detail)

    # -- results -------------------------------------------------------------------

    def _optimal(self, t_s: float, u: np.ndarray, warm: Any, start: float,
                 detail: str) -> ControlStep:
        u.flags.writeable = False  # shared by the result and the memory
        # Positional: measurably cheaper than keywords on this path (fields in their order).
        return ControlStep(u[0], u, "optimal", time.perf_counter() - start,
                           MpcMemory(t_s, u, warm), detail)

    def _mixed(self, t_s: float, x0: np.ndarray, reference: np.ndarray, u: np.ndarray,
               warm: Any, status: list[int], failed: dict[int, str], memory: MpcMemory | None,
               start: float, detail: str) -> ControlStep:
        """Some joint is on a recovery plan or has no plan: each such joint its own."""
        n = self.horizon
        fallbacks = []
        planned = [n] * N_JOINTS
        worst = "optimal"
        u_unc = self.gain.sequence(x0, reference) if failed else None
        for j, st in enumerate(status):
            if j in failed:
                path, u[:, j], planned[j] = self._joint_fallback(j, t_s, u_unc[:, j], memory)
                fallbacks.append((j, path, failed[j]))
                worst = path if worst != "fallback-gain" else worst
            elif st & _RECOVERY:
                fallbacks.append((j, "recovery", _recovery_reason(st)))
                if worst == "optimal":
                    worst = "recovery"
        u.flags.writeable = False
        new_memory = MpcMemory(t_s, u, warm, None if min(planned) == n else tuple(planned))
        return ControlStep(u[0], u, worst, time.perf_counter() - start, new_memory, detail,
                           tuple(fallbacks))

    def _joint_fallback(self, j: int, t_s: float, u_unc: np.ndarray,
                        memory: MpcMemory | None) -> tuple[str, np.ndarray, int]:
        """(path, inputs (N,), planned rows) for joint j without a plan of its own."""
        n = self.horizon
        if memory is not None and math.isfinite(memory.t_s):
            k = max(0, step_index(t_s, memory.t_s, self.dt_s))
            left = (n if memory.planned is None else memory.planned[j]) - k
            if left > 0:
                column = np.concatenate([memory.u_sequence[k:, j], np.zeros(k)])
                return "fallback-shifted", column, left
        column = np.clip(np.nan_to_num(u_unc, nan=0.0, posinf=0.0, neginf=0.0),
                         -self.qp.u_max, self.qp.u_max)
        return "fallback-gain", column, 0

    def _invalid(self, joints: Any, why: str, start: float,
                 memory: MpcMemory | None) -> ControlStep:
        """u = 0 for every joint; the memory (the last good plan) survives."""
        fallbacks = tuple((j, "invalid-input", why) for j in joints)
        return ControlStep(self._zero_seq[0], self._zero_seq, "invalid-input",
                           time.perf_counter() - start, memory, why, fallbacks)
