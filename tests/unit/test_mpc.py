"""The MPC against reference solutions that do not share its condensing or its solvers.

Oracles: discrete LQR (DARE) for the unconstrained problem with the LQR cost-to-go as
terminal weight; a KKT system of the un-condensed problem (states and inputs as
variables, the dynamics as equalities) built here from the paper's definitions, which
certifies a solution optimal (primal feasible, multipliers of the right sign) or not.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings, strategies
from scipy.linalg import solve_discrete_are

from nmpc_testbed.control.model import JointModel, discretize, propagate
from nmpc_testbed.control.mpc import Mpc, MpcMemory, MpcWeights, _DaqpBackend, _data_maps

DT = 0.05
N = 30
QX = np.diag([13.0, 1.8])
QU = 0.01


@pytest.fixture(scope="module")
def daqp() -> Mpc:
    return Mpc.build(JointModel(), DT, horizon=N, solver="daqp")


@pytest.fixture(scope="module")
def osqp() -> Mpc:
    return Mpc.build(JointModel(), DT, horizon=N, solver="osqp")


def hold_reference(targets_rad: np.ndarray, horizon: int = N) -> np.ndarray:
    ref = np.zeros((horizon + 1, 6, 2))
    ref[:, :, 0] = np.asarray(targets_rad)
    return ref


def sine_reference(t_s: float, amplitude: float = 1.0, period_s: float = 6.0) -> np.ndarray:
    t = t_s + DT * np.arange(N + 1)
    w = 2 * np.pi / period_s
    ref = np.zeros((N + 1, 6, 2))
    ref[:, 0, 0] = amplitude * np.sin(w * t)
    ref[:, 0, 1] = amplitude * w * np.cos(w * t)
    return ref


def kkt_certify(x0: np.ndarray, r: np.ndarray, u: np.ndarray, tol: float = 1e-7) -> tuple[bool, np.ndarray]:
    """For one joint: is ``u`` (N,) the optimum of the paper's QP? Builds the un-condensed
    QP in z = (x_1..x_N, u_0..u_{N-1}), takes as active every bound that ``u`` meets
    to 1e-9, solves the KKT system of the equality-constrained problem, and checks
    feasibility and multiplier signs. Returns (optimal, the KKT solution's u)."""
    dm = discretize(JointModel(), DT)
    a, b = dm.a, dm.b[:, 0]
    nx, nu = 2 * N, N
    nz = nx + nu
    # cost: sum (x_i - r_i)^T Qx (x_i - r_i) + Qu u^2  ->  0.5 z^T P z + q^T z
    p = np.zeros((nz, nz))
    q = np.zeros(nz)
    for i in range(N):
        p[2 * i:2 * i + 2, 2 * i:2 * i + 2] = 2 * QX
        q[2 * i:2 * i + 2] = -2 * QX @ r[2 * i:2 * i + 2]
    p[nx:, nx:] = 2 * QU * np.eye(nu)
    # dynamics: x_{i+1} - A x_i - B u_i = 0 (x_0 given)
    aeq = np.zeros((nx, nz))
    beq = np.zeros(nx)
    for i in range(N):
        aeq[2 * i:2 * i + 2, 2 * i:2 * i + 2] = np.eye(2)
        if i > 0:
            aeq[2 * i:2 * i + 2, 2 * (i - 1):2 * i] = -a
        aeq[2 * i:2 * i + 2, nx + i] = -b
    beq[:2] = a @ x0
    # the states u gives, and which bounds are active
    x = np.zeros(nx)
    state = x0.copy()
    for i in range(N):
        state = a @ state + b * u[i]
        x[2 * i:2 * i + 2] = state
    z = np.concatenate([x, u])
    bound = np.concatenate([np.tile([6.0, 3.14], N), np.full(N, 4.0)])
    upper = np.flatnonzero(z >= bound - 1e-9)
    lower = np.flatnonzero(z <= -bound + 1e-9)
    rows = [np.eye(nz)[i] for i in upper] + [np.eye(nz)[i] for i in lower]
    c = np.array(rows).reshape(len(rows), nz)
    d = np.concatenate([bound[upper], -bound[lower]])
    m_eq, m_act = aeq.shape[0], c.shape[0]
    kkt = np.zeros((nz + m_eq + m_act, nz + m_eq + m_act))
    kkt[:nz, :nz] = p
    kkt[:nz, nz:nz + m_eq] = aeq.T
    kkt[:nz, nz + m_eq:] = c.T
    kkt[nz:nz + m_eq, :nz] = aeq
    kkt[nz + m_eq:, :nz] = c
    rhs = np.concatenate([-q, beq, d])
    sol = np.linalg.solve(kkt, rhs)
    z_kkt = sol[:nz]
    mu = sol[nz + m_eq:]
    # multiplier of an upper bound >= 0, of a lower bound <= 0 (P z + q + A^T nu + C^T mu = 0)
    mu_ok = np.all(mu[:len(upper)] >= -tol) and np.all(mu[len(upper):] <= tol)
    feasible = np.all(np.abs(z_kkt) <= bound + tol)
    return bool(mu_ok and feasible), z_kkt[nx:]


def closed_loop_states(mpc: Mpc, reference_at, x0: np.ndarray, steps: int) -> list:
    """(t, x, reference) of a no-delay closed loop with the exact plant at dt."""
    out = []
    x = x0.copy()
    memory = None
    for k in range(steps):
        t = k * DT
        ref = reference_at(t)
        out.append((t, x.copy(), ref))
        st = mpc.step(t, x, ref, memory)
        memory = st.memory
        q, qd = propagate(x[:, 0], x[:, 1], st.u0, DT)
        x = np.column_stack([q, qd])
    return out


def test_unconstrained_mpc_with_dare_terminal_cost_is_lqr() -> None:
    dm = discretize(JointModel(), DT)
    a, b = dm.a, dm.b
    p = solve_discrete_are(a, b, QX, np.array([[QU]]))
    k_lqr = np.linalg.solve(QU + b.T @ p @ b, b.T @ p @ a)  # u = -K x
    mpc = Mpc.build(JointModel(), DT, horizon=N,
                    weights=MpcWeights(terminal=(tuple(p[0]), tuple(p[1]))))
    np.testing.assert_allclose(mpc.gain.k_state[0], -k_lqr[0], rtol=1e-9, atol=1e-9)
    # and the step itself, for states small enough that no bound is touched
    x0 = np.column_stack([np.linspace(-0.05, 0.05, 6), np.linspace(0.02, -0.02, 6)])
    st = mpc.step(0.0, x0, np.zeros((N + 1, 6, 2)), None)
    assert st.status == "optimal"
    np.testing.assert_allclose(st.u0, -(x0 @ k_lqr[0]), atol=1e-10)


def test_paper_weights_are_the_default(daqp: Mpc) -> None:
    w = daqp.weights
    assert (w.q_angle, w.q_velocity, w.q_input, w.terminal) == (13.0, 1.8, 0.01, None)


def test_unconstrained_optimum_matches_kkt(daqp: Mpc) -> None:
    rng = np.random.default_rng(7)
    x0 = np.column_stack([rng.uniform(-0.05, 0.05, 6), rng.uniform(-0.05, 0.05, 6)])
    ref = hold_reference(rng.uniform(-0.05, 0.05, 6))
    st = daqp.step(0.0, x0, ref, None)
    assert st.detail == "unconstrained optimum"
    r = ref[1:].transpose(1, 0, 2).reshape(6, 2 * N)
    for j in range(6):
        ok, u_kkt = kkt_certify(x0[j], r[j], st.u_sequence[:, j])
        assert ok
        np.testing.assert_allclose(st.u_sequence[:, j], u_kkt, atol=1e-9)


def staircase_reference_at(t: float) -> np.ndarray:
    """Steps of growing size on joints 1..5 at t = 0.5 s (the preview sees them coming),
    a sine on joint 0 that jumps at the same time: long saturated stretches at the start,
    in the middle and at the end of the horizon, of both signs."""
    targets = np.array([2.5, -2.0, 1.5, -1.0, 0.5, 0.2])
    ref = hold_reference(targets if t >= 0.5 else np.zeros(6))
    ref[:, 0] = sine_reference(t)[:, 0] + (targets[0] if t >= 0.5 else 0.0)
    t_rows = t + DT * np.arange(N + 1)
    ref[:, 1:, 0] = np.where(t_rows[:, None] >= 0.5, targets[1:], 0.0)
    return ref


def assert_certified(x: np.ndarray, ref: np.ndarray, u_sequence: np.ndarray, what: str) -> None:
    r = ref[1:].transpose(1, 0, 2).reshape(6, 2 * N)
    for j in range(6):
        ok, u_kkt = kkt_certify(x[j], r[j], u_sequence[:, j])
        assert ok, f"{what}: joint {j} is not the optimum"
        np.testing.assert_allclose(u_sequence[:, j], u_kkt, atol=1e-8)


def detail_count(detail: str, key: str) -> int:
    return int(detail.split(f"{key}=")[1].split()[0])


def test_every_path_gives_the_certified_optimum(daqp: Mpc) -> None:
    # A closed loop through the unconstrained shortcut and the active-set solver, with
    # the active set carried from step to step in the memory.
    states = closed_loop_states(daqp, staircase_reference_at, np.zeros((6, 2)), 160)
    memory = None
    constrained_steps = iterations = 0
    for t, x, ref in states:
        st = daqp.step(t, x, ref, memory)
        memory = st.memory
        assert st.status == "optimal"
        if st.detail != "unconstrained optimum":
            constrained_steps += 1
            iterations += detail_count(st.detail, "iterations")
            assert detail_count(st.detail, "daqp") == 0  # the C solver needs no help here
        assert_certified(x, ref, st.u_sequence, f"t={t} ({st.detail})")
    assert constrained_steps >= 20 and iterations > 0


def test_daqp_solves_what_the_active_set_solver_gives_up(daqp: Mpc) -> None:
    # With no iterations allowed, the C solver keeps only the joints whose previous active
    # set is still optimal and hands the others to DAQP: the same certified optimum, and
    # DAQP's active set is carried on.
    qp, gain = daqp.qp, daqp.gain
    no_iterations = Mpc(horizon=N, dt_s=DT, solver="daqp", weights=daqp.weights,
                        model=daqp.model, qp=qp, gain=gain,
                        backend=_DaqpBackend(qp, _data_maps(qp, gain), max_iterations=0))
    states = closed_loop_states(daqp, staircase_reference_at, np.zeros((6, 2)), 60)
    memory = None
    by_daqp = 0
    for t, x, ref in states:
        st = no_iterations.step(t, x, ref, memory)
        memory = st.memory
        assert st.status == "optimal"
        if st.detail != "unconstrained optimum" and detail_count(st.detail, "daqp"):
            by_daqp += detail_count(st.detail, "daqp")
            assert "daqp iterations=" in st.detail
        assert_certified(x, ref, st.u_sequence, f"t={t} ({st.detail})")
    assert by_daqp >= 10


def test_velocity_bound_active_set_is_certified(daqp: Mpc) -> None:
    # A 5.5 rad move is velocity-limited: predicted-state rows (not only input bounds)
    # are in the active set, entering and leaving it as the move goes on.
    targets = np.array([5.5, -5.5, 4.0, -3.0, 0.0, 0.0])
    states = closed_loop_states(daqp, lambda t: hold_reference(targets), np.zeros((6, 2)), 60)
    memory = None
    state_rows_active = 0
    for t, x, ref in states:
        st = daqp.step(t, x, ref, memory)
        memory = st.memory
        assert st.status == "optimal"
        assert_certified(x, ref, st.u_sequence, f"t={t} ({st.detail})")
        if isinstance(st.memory.warm, np.ndarray):
            state_rows_active += int(np.count_nonzero(st.memory.warm[:, N:]))
    assert state_rows_active >= 20


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(seed=strategies.integers(0, 2**32 - 1))
def test_random_states_and_any_warm_start_give_the_certified_optimum(daqp: Mpc, seed: int) -> None:
    # States and references far from each other (saturation, velocity limits, both signs),
    # and warm starts that are garbage: random flags, every row active (linearly dependent),
    # the wrong signs. The answer must not depend on where the search starts.
    rng = np.random.default_rng(seed)
    x0 = np.column_stack([rng.uniform(-5.5, 5.5, 6), rng.uniform(-3.0, 3.0, 6)])
    ref = np.zeros((N + 1, 6, 2))
    ref[:, :, 0] = rng.uniform(-5.8, 5.8, 6) + rng.uniform(-0.5, 0.5, (N + 1, 1)) * rng.uniform(0, 1, 6)
    cold = daqp.step(0.0, x0, ref, None)
    if cold.status != "optimal":  # e.g. a velocity no input can bring under the bound in time
        assert cold.status == "fallback-gain"
        return
    assert_certified(x0, ref, cold.u_sequence, f"seed {seed} ({cold.detail})")
    flags = [rng.choice(np.array([0, 0, 0, 1, 3], dtype=np.intc), (6, 3 * N)),
             np.ones((6, 3 * N), dtype=np.intc), np.full((6, 3 * N), 3, dtype=np.intc)]
    for warm in flags:
        st = daqp.step(0.0, x0, ref, MpcMemory(0.0, cold.u_sequence, warm))
        assert st.status == "optimal"
        np.testing.assert_allclose(st.u_sequence, cold.u_sequence, atol=1e-9)


@pytest.mark.parametrize("horizon", [1, 2, 7, 60])
def test_other_horizons_agree_with_osqp(horizon: int) -> None:
    # Other problem sizes through the C solver (N inputs, 3N rows), against OSQP.
    daqp_n = Mpc.build(JointModel(), DT, horizon=horizon, solver="daqp")
    osqp_n = Mpc.build(JointModel(), DT, horizon=horizon, solver="osqp")
    rng = np.random.default_rng(horizon)
    memory_d = memory_o = None
    constrained = 0
    for k in range(15):
        x0 = np.column_stack([rng.uniform(-4, 4, 6), rng.uniform(-1.5, 1.5, 6)])
        ref = hold_reference(rng.uniform(-5, 5, 6), horizon=horizon)
        sd = daqp_n.step(k * DT, x0, ref, memory_d)
        so = osqp_n.step(k * DT, x0, ref, memory_o)
        memory_d, memory_o = sd.memory, so.memory
        assert sd.status == so.status == "optimal"
        constrained += sd.detail != "unconstrained optimum"
        np.testing.assert_allclose(so.u_sequence, sd.u_sequence, atol=1e-5)
    assert constrained >= 10


def test_active_set_solver_rejects_buffers_of_the_wrong_size(daqp: Mpc) -> None:
    from nmpc_testbed.control import _active_set

    n, nc = N, 3 * N
    args = [np.eye(nc), np.zeros((6, nc)), np.zeros((6, nc), dtype=np.intc), np.zeros((6, n)),
            np.zeros((6, nc), dtype=np.intc), np.zeros(6, dtype=np.intc)]
    assert _active_set.solve(*args, n, 4.0, 1e-9, 1e-9, 10) == 0
    for k, bad in [(0, np.eye(nc - 1)), (3, np.zeros((6, n - 1))),
                   (2, np.zeros((6, nc), dtype=np.int16)), (4, np.zeros((5, nc), dtype=np.intc))]:
        wrong = list(args)
        wrong[k] = bad
        with pytest.raises(ValueError, match="expected"):
            _active_set.solve(*wrong, n, 4.0, 1e-9, 1e-9, 10)
    with pytest.raises(ValueError, match="n must"):
        _active_set.solve(*args, 0, 4.0, 1e-9, 1e-9, 10)


def test_osqp_and_daqp_agree(daqp: Mpc, osqp: Mpc) -> None:
    rng = np.random.default_rng(3)
    memory_d = memory_o = None
    for k in range(25):
        x0 = np.column_stack([rng.uniform(-2, 2, 6), rng.uniform(-2, 2, 6)])
        ref = hold_reference(rng.uniform(-3, 3, 6))
        sd = daqp.step(k * DT, x0, ref, memory_d)
        so = osqp.step(k * DT, x0, ref, memory_o)
        memory_d, memory_o = sd.memory, so.memory
        assert sd.status == so.status == "optimal"
        np.testing.assert_allclose(so.u0, sd.u0, atol=1e-6)
        np.testing.assert_allclose(so.u_sequence, sd.u_sequence, atol=1e-5)


@pytest.mark.parametrize("solver", ["daqp", "osqp"])
def test_bounds_hold_at_every_step(solver: str, daqp: Mpc, osqp: Mpc) -> None:
    mpc = daqp if solver == "daqp" else osqp
    targets = np.array([3.0, -3.0, 5.5, -2.0, 1.0, 0.0])
    states = closed_loop_states(mpc, lambda t: hold_reference(targets), np.zeros((6, 2)), 60)
    memory = None
    saturated = 0
    for t, x, ref in states:
        st = mpc.step(t, x, ref, memory)
        memory = st.memory
        assert st.status == "optimal"
        assert np.all(np.abs(st.u_sequence) <= 4.0)
        assert np.array_equal(st.u_sequence[0], st.u0)
        assert st.u_sequence.shape == (N, 6)
        pred = mpc.predict(x, st.u_sequence)
        assert np.all(np.abs(pred[:, :, 0]) <= 6.0 + 1e-9)
        assert np.all(np.abs(pred[:, :, 1]) <= 3.14 + 1e-9)
        saturated += int(np.any(np.abs(st.u0) >= 4.0 - 1e-9))
    assert saturated >= 5  # the bounds were active, not merely unused
    # and the loop got there: the 5.5 rad move is velocity-limited, still done in 60 steps
    final = states[-1][1]
    np.testing.assert_allclose(final[:, 0], targets, atol=0.05)


@pytest.mark.parametrize("solver", ["daqp", "osqp"])
def test_infeasible_state_falls_back_shifted_then_gain(solver: str, daqp: Mpc, osqp: Mpc) -> None:
    mpc = daqp if solver == "daqp" else osqp
    ref = hold_reference(np.full(6, 0.5))
    good = mpc.step(1.0, np.zeros((6, 2)), ref, None)
    assert good.status == "optimal"
    # 5 rad/s: even -4 rad/s^2 cannot bring x_1 under 3.14 rad/s, so no input is feasible
    bad_x0 = np.zeros((6, 2))
    bad_x0[2, 1] = 5.0
    st = mpc.step(1.0 + 3 * DT, bad_x0, ref, good.memory)
    assert st.status == "fallback-shifted"
    expected = np.vstack([good.u_sequence[3:], np.zeros((3, 6))])
    np.testing.assert_array_equal(st.u_sequence, expected)
    assert np.array_equal(st.u0, st.u_sequence[0])
    # the memory still holds the original plan, so a second failure shifts further
    st2 = mpc.step(1.0 + 5 * DT, bad_x0, ref, st.memory)
    assert st2.status == "fallback-shifted"
    np.testing.assert_array_equal(st2.u_sequence[: N - 5], good.u_sequence[5:])
    # once the plan is used up: the unconstrained gain, clipped
    st3 = mpc.step(1.0 + N * DT, bad_x0, ref, st2.memory)
    assert st3.status == "fallback-gain"
    expected = np.clip(mpc.unconstrained(bad_x0, ref), -4, 4)
    np.testing.assert_allclose(st3.u_sequence, expected, atol=1e-12)
    # with no memory at all, straight to the gain
    st4 = mpc.step(0.0, bad_x0, ref, None)
    assert st4.status == "fallback-gain"
    for s in (st, st2, st3, st4):
        assert np.all(np.isfinite(s.u_sequence)) and np.all(np.abs(s.u_sequence) <= 4.0)


# inf * 0 in the step's product is how the bad value is spotted; numpy says so.
@pytest.mark.filterwarnings("ignore:invalid value encountered in matmul:RuntimeWarning")
@pytest.mark.parametrize("solver", ["daqp", "osqp"])
@pytest.mark.parametrize("where", ["x0-angle", "x0-velocity", "ref-row0", "ref-last", "time"])
@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_input_gives_zeros(solver: str, where: str, bad: float, daqp: Mpc,
                                      osqp: Mpc) -> None:
    mpc = daqp if solver == "daqp" else osqp
    x0 = np.zeros((6, 2))
    ref = hold_reference(np.full(6, 0.1))
    t = 0.0
    if where == "x0-angle":
        x0[3, 0] = bad
    elif where == "x0-velocity":
        x0[0, 1] = bad
    elif where == "ref-row0":
        ref[0, 5, 1] = bad
    elif where == "ref-last":
        ref[N, 1, 0] = bad
    else:
        t = bad
    previous = MpcMemory(t_s=0.0, u_sequence=np.ones((N, 6)), warm=None)
    st = mpc.step(t, x0, ref, previous)
    assert st.status == "invalid-input"
    assert np.array_equal(st.u0, np.zeros(6))
    assert np.array_equal(st.u_sequence, np.zeros((N, 6)))
    assert st.memory is previous  # the last good plan survives a bad sample


@pytest.mark.parametrize("solver", ["daqp", "osqp"])
def test_warm_start_gives_the_same_answer(solver: str, daqp: Mpc, osqp: Mpc) -> None:
    mpc = daqp if solver == "daqp" else osqp
    tol = 1e-10 if solver == "daqp" else 1e-6
    states = closed_loop_states(mpc, lambda t: hold_reference(np.array([2.0, -1.5, 1, 0.5, 0, 0])),
                                np.zeros((6, 2)), 30)
    memory = None
    for t, x, ref in states:
        warm = mpc.step(t, x, ref, memory)
        cold = mpc.step(t, x, ref, None)
        memory = warm.memory
        np.testing.assert_allclose(warm.u_sequence, cold.u_sequence, atol=tol)


def test_memory_of_another_kind_is_ignored(daqp: Mpc) -> None:
    ref = hold_reference(np.full(6, 1.0))
    a = daqp.step(0.0, np.zeros((6, 2)), ref, None)
    b = daqp.step(0.0, np.zeros((6, 2)), ref, {"integral": 1.0})
    c = daqp.step(0.0, np.zeros((6, 2)), ref, MpcMemory(0.0, np.zeros((5, 6)), "junk"))
    np.testing.assert_array_equal(a.u_sequence, b.u_sequence)
    np.testing.assert_allclose(a.u_sequence, c.u_sequence, atol=1e-12)


def test_results_cannot_be_changed_through_the_memory(daqp: Mpc) -> None:
    st = daqp.step(0.0, np.zeros((6, 2)), hold_reference(np.full(6, 0.01)), None)
    with pytest.raises(ValueError):
        st.u_sequence[0, 0] = 1.0


def test_wrong_shapes_are_programming_errors(daqp: Mpc) -> None:
    with pytest.raises(ValueError, match="x0"):
        daqp.step(0.0, np.zeros((6, 3)), hold_reference(np.zeros(6)), None)
    with pytest.raises(ValueError, match="reference"):
        daqp.step(0.0, np.zeros((6, 2)), hold_reference(np.zeros(6), horizon=N - 1), None)


@pytest.mark.parametrize(("kwargs", "match"), [
    ({"solver": "cvxpy"}, "solver"),
    ({"horizon": 0}, "horizon"),
    ({"horizon": 2.5}, "horizon"),
    ({"dt_s": 0.0}, "dt_s"),
    ({"dt_s": float("nan")}, "dt_s"),
    ({"weights": MpcWeights(q_input=0.0)}, "q_input"),
    ({"weights": MpcWeights(q_angle=-1.0)}, "q_angle"),
    ({"weights": MpcWeights(terminal=((1.0, 2.0), (0.0, 1.0)))}, "terminal"),
])
def test_build_rejects_bad_settings(kwargs: dict, match: str) -> None:
    args = {"dt_s": DT} | kwargs
    with pytest.raises(ValueError, match=match):
        Mpc.build(JointModel(), **args)


def test_horizon_and_period_are_respected() -> None:
    mpc = Mpc.build(JointModel(), 0.02, horizon=7)
    st = mpc.step(0.0, np.zeros((6, 2)), hold_reference(np.full(6, 0.3), horizon=7), None)
    assert st.u_sequence.shape == (7, 6)
    assert (mpc.horizon, mpc.dt_s, mpc.name) == (7, 0.02, "mpc")
