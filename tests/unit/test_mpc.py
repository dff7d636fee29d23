"""The MPC against reference solutions that do not share its condensing or its solvers.

Oracles: discrete LQR (DARE) for the unconstrained problem with the LQR cost-to-go as
terminal weight; ``benchmarks.mpc_reference.exact_hard``, the certified optimum of the
un-condensed problem (states and inputs as variables, the dynamics as equalities) built
from the paper's definitions alone: an interior-point solve, then the KKT system on its
active set, accepted only where every KKT condition holds.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings, strategies
from scipy.linalg import solve_discrete_are

from benchmarks.mpc_reference import exact_hard, problems_from_steps
from nmpc_testbed.control import _active_set
from nmpc_testbed.control.base import ControlStep, count_fallbacks
from nmpc_testbed.control.model import JointModel, discretize, propagate
from nmpc_testbed.control.mpc import (
    Mpc,
    MpcMemory,
    MpcWeights,
    _condense,
    _DaqpBackend,
    _gain,
    _OsqpBackend,
)

DT = 0.05
N = 30
QX = np.diag([13.0, 1.8])
QU = 0.01


@pytest.fixture(scope="module")
def daqp() -> Mpc:
    return Mpc.build(JointModel(), DT, horizon=N, solver="daqp")


def with_backend(horizon: int, make) -> Mpc:
    """An Mpc whose backend ``make(dm, qp, gain, weights)`` builds (a test's own limits)."""
    weights = MpcWeights()
    dm = discretize(JointModel(), DT)
    qp = _condense(dm, horizon, weights)
    gain = _gain(qp)
    return Mpc(horizon=horizon, dt_s=DT, solver="test", weights=weights, model=dm, qp=qp,
               gain=gain, backend=make(dm, qp, gain, weights))


def osqp_mpc(horizon: int = N, budget_s: float = 5.0) -> Mpc:
    """The OSQP backend with time enough that no test depends on the machine's speed (its
    real budget, half the period, is the benchmark's business; see the time-limit test)."""
    return with_backend(horizon, lambda dm, qp, gain, w: _OsqpBackend(dm, qp, gain, w, budget_s))


@pytest.fixture(scope="module")
def osqp() -> Mpc:
    return osqp_mpc()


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


def assert_exact(cases: list, plans: list, atol: float = 1e-9) -> None:
    """Every joint of every (t, x, reference) case is certified by the reference, and its
    plan (N, 6) equals the reference's optimum."""
    problem, where = problems_from_steps(cases, DT)
    exact = exact_hard(problem)
    for k, (i, j) in enumerate(where):
        assert exact.certified[k], f"case {i} joint {j}: the reference did not certify it"
        np.testing.assert_allclose(plans[i][:, j], exact.u[k], atol=atol, rtol=0,
                                   err_msg=f"case {i} joint {j}")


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


def test_unconstrained_optimum_matches_the_reference(daqp: Mpc) -> None:
    rng = np.random.default_rng(7)
    x0 = np.column_stack([rng.uniform(-0.05, 0.05, 6), rng.uniform(-0.05, 0.05, 6)])
    ref = hold_reference(rng.uniform(-0.05, 0.05, 6))
    st = daqp.step(0.0, x0, ref, None)
    assert st.detail == "unconstrained optimum"
    assert_exact([(0.0, x0, ref)], [st.u_sequence])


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


def detail_count(detail: str, key: str) -> int:
    return int(detail.split(f"{key}=")[1].split()[0])


def run_loop(mpc: Mpc, states: list) -> list[ControlStep]:
    """``mpc`` stepped through states in order, its memory threaded."""
    memory, out = None, []
    for t, x, ref in states:
        st = mpc.step(t, x, ref, memory)
        memory = st.memory
        out.append(st)
    return out


def test_every_path_gives_the_certified_optimum(daqp: Mpc) -> None:
    # A closed loop through the unconstrained shortcut and the C solver (PDAS, warm-started
    # from the memory's active set shifted in time), against the reference.
    states = closed_loop_states(daqp, staircase_reference_at, np.zeros((6, 2)), 160)
    steps = run_loop(daqp, states)
    constrained = [st for st in steps if st.detail != "unconstrained optimum"]
    assert all(st.status == "optimal" for st in steps)
    assert len(constrained) >= 20 and sum(detail_count(st.detail, "pdas") for st in constrained) > 0
    # the C solver needs no help here
    assert all(detail_count(st.detail, "daqp") == 0 for st in constrained)
    assert_exact(states, [st.u_sequence for st in steps])


def test_the_dual_method_solves_what_pdas_leaves() -> None:
    # No PDAS iterations: every constrained joint goes to the dual (Goldfarb-Idnani) method.
    dual_only = with_backend(N, lambda dm, qp, gain, w: _DaqpBackend(dm, qp, gain, w,
                                                                      pdas_iterations=0))
    states = closed_loop_states(dual_only, staircase_reference_at, np.zeros((6, 2)), 60)
    steps = run_loop(dual_only, states)
    constrained = [st for st in steps if st.detail != "unconstrained optimum"]
    assert sum(detail_count(st.detail, "dual joints") for st in constrained) >= 20
    assert all(detail_count(st.detail, "pdas") == 0 for st in constrained)
    assert_exact(states, [st.u_sequence for st in steps])


def test_daqp_solves_what_the_c_solver_gives_up(daqp: Mpc) -> None:
    # With no iterations allowed, the C solver keeps only the joints whose previous active
    # set is still optimal and hands the others to DAQP: the same certified optimum, and
    # DAQP's active set is carried on.
    none = with_backend(N, lambda dm, qp, gain, w: _DaqpBackend(dm, qp, gain, w, max_iterations=0,
                                                                 pdas_iterations=0))
    states = closed_loop_states(daqp, staircase_reference_at, np.zeros((6, 2)), 60)
    steps = run_loop(none, states)
    assert all(st.status == "optimal" for st in steps)
    assert sum(detail_count(st.detail, "daqp") for st in steps if "daqp=" in st.detail) >= 10
    assert_exact(states, [st.u_sequence for st in steps])


def test_velocity_bound_active_set_is_certified(daqp: Mpc) -> None:
    # A 5.5 rad move is velocity-limited: predicted-state rows (not only input bounds)
    # are in the active set, entering and leaving it as the move goes on.
    targets = np.array([5.5, -5.5, 4.0, -3.0, 0.0, 0.0])
    states = closed_loop_states(daqp, lambda t: hold_reference(targets), np.zeros((6, 2)), 60)
    steps = run_loop(daqp, states)
    assert all(st.status == "optimal" for st in steps)
    state_rows_active = sum(int(np.count_nonzero(st.memory.warm[:, N:])) for st in steps)
    assert state_rows_active >= 20
    assert_exact(states, [st.u_sequence for st in steps])


@settings(max_examples=20, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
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
    assert cold.status in ("optimal", "recovery")
    recovering = {j for j, path, _why in cold.fallbacks if path == "recovery"}
    problem, where = problems_from_steps([(0.0, x0, ref)], DT)
    exact = exact_hard(problem)
    for k, (_i, j) in enumerate(where):
        if j in recovering:  # no input meets every bound: a recovery plan (test_mpc_recovery)
            assert exact.infeasible[k]
        else:
            assert exact.certified[k]
            np.testing.assert_allclose(cold.u_sequence[:, j], exact.u[k], atol=1e-9, rtol=0)
    flags = [rng.choice(np.array([0, 0, 0, 1, 3], dtype=np.intc), (6, 3 * N)),
             np.ones((6, 3 * N), dtype=np.intc), np.full((6, 3 * N), 3, dtype=np.intc)]
    for warm in flags:
        st = daqp.step(0.0, x0, ref, MpcMemory(0.0, cold.u_sequence, warm))
        assert st.status == cold.status
        np.testing.assert_allclose(st.u_sequence, cold.u_sequence, atol=1e-9, rtol=0)


@pytest.mark.parametrize("horizon", [1, 2, 7, 60])
def test_other_horizons_agree_with_osqp(horizon: int) -> None:
    # Other problem sizes through the C solver (N inputs, 3N rows), against OSQP.
    daqp_n = Mpc.build(JointModel(), DT, horizon=horizon, solver="daqp")
    osqp_n = osqp_mpc(horizon)
    rng = np.random.default_rng(horizon)
    memory_d = memory_o = None
    constrained = 0
    for k in range(15):
        x0 = np.column_stack([rng.uniform(-4, 4, 6), rng.uniform(-1.5, 1.5, 6)])
        ref = hold_reference(rng.uniform(-5, 5, 6), horizon=horizon)
        sd = daqp_n.step(k * DT, x0, ref, memory_d)
        so = osqp_n.step(k * DT, x0, ref, memory_o)
        memory_d, memory_o = sd.memory, so.memory
        assert sd.status == so.status == "optimal", so.fallbacks
        constrained += sd.detail != "unconstrained optimum"
        np.testing.assert_allclose(so.u_sequence, sd.u_sequence, atol=1e-9, rtol=0)
    assert constrained >= 10


def test_c_solver_rejects_buffers_of_the_wrong_size(daqp: Mpc) -> None:
    n, nc = N, 3 * N
    kernel = daqp._backend._kernel
    args = [np.zeros((6, 2)), np.zeros((n + 1, 6, 2)), kernel.kx_t, kernel.kr_t, kernel.gram,
            np.zeros((6, nc), dtype=np.intc), 0, np.zeros((n, 6)), np.zeros((6, nc), dtype=np.intc),
            np.zeros(6, dtype=np.intc)]
    assert _active_set.solve(*args, *kernel.tail) == (0, 0, 0, 0)
    for k, bad in [(4, np.eye(nc - 1)), (7, np.zeros((n - 1, 6))), (1, np.zeros((n, 6, 2))),
                   (5, np.zeros((6, nc), dtype=np.int16)), (8, np.zeros((5, nc), dtype=np.intc))]:
        wrong = list(args)
        wrong[k] = bad
        with pytest.raises(ValueError, match="expected"):
            _active_set.solve(*wrong, *kernel.tail)
    with pytest.raises(ValueError, match="n must"):
        _active_set.solve(*args, 0, *kernel.tail[1:])


def test_osqp_and_daqp_agree(daqp: Mpc, osqp: Mpc) -> None:
    rng = np.random.default_rng(3)
    memory_d = memory_o = None
    for k in range(25):
        x0 = np.column_stack([rng.uniform(-2, 2, 6), rng.uniform(-2, 2, 6)])
        ref = hold_reference(rng.uniform(-3, 3, 6))
        sd = daqp.step(k * DT, x0, ref, memory_d)
        so = osqp.step(k * DT, x0, ref, memory_o)
        memory_d, memory_o = sd.memory, so.memory
        assert sd.status == so.status == "optimal", so.fallbacks
        # OSQP's answer is certified, then exact: the same optimum
        np.testing.assert_allclose(so.u_sequence, sd.u_sequence, atol=1e-9, rtol=0)


def test_osqp_out_of_time_falls_back_and_says_why() -> None:
    # A budget no solve fits in: no joint is certified, every one falls back on its own and
    # names the time limit (the first joint ran out of it, the others got none).
    starved = osqp_mpc(budget_s=1e-9)
    ref = hold_reference(np.array([3.0, -3.0, 2.0, -2.0, 1.0, -1.0]))
    st = starved.step(0.0, np.zeros((6, 2)), ref, None)
    assert st.status == "fallback-gain"
    assert [j for j, _p, _w in st.fallbacks] == list(range(6))
    assert all(path == "fallback-gain" and "time" in why for _j, path, why in st.fallbacks)
    assert np.all(np.abs(st.u_sequence) <= 4.0)
    counts: dict[str, int] = {}
    count_fallbacks(counts, st)
    assert sum(counts.values()) == 6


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


def failing_daqp(horizon: int = N) -> Mpc:
    """A default backend whose every constrained joint fails: no iterations for the C solver
    and DAQP always giving up (its iteration limit)."""
    def make(dm, qp, gain, w):
        backend = _DaqpBackend(dm, qp, gain, w, max_iterations=0, pdas_iterations=0)
        backend._solve_one = lambda f, upper, lower, sense: (None, 0.0, -4, {})
        return backend
    return with_backend(horizon, make)


def test_a_failed_joint_falls_back_on_its_own_shifted_then_gain(daqp: Mpc) -> None:
    failing = failing_daqp()
    # joint 2 far from its target (constrained, so it fails); the others near theirs
    # (unconstrained: their optimum needs no solve)
    targets = np.array([0.02, -0.01, 3.0, 0.01, 0.0, -0.02])
    ref = hold_reference(targets)
    good = daqp.step(1.0, np.zeros((6, 2)), ref, None)
    assert good.status == "optimal"
    x = np.zeros((6, 2))
    x[2, 0] = 0.5
    st = failing.step(1.0 + 3 * DT, x, ref, good.memory)
    healthy = daqp.step(1.0 + 3 * DT, x, ref, good.memory)
    assert st.status == "fallback-shifted"
    assert st.fallbacks == ((2, "fallback-shifted", "iteration-limit, then daqp iteration-limit"),)
    np.testing.assert_array_equal(st.u_sequence[:, 2],
                                  np.concatenate([good.u_sequence[3:, 2], np.zeros(3)]))
    others = [0, 1, 3, 4, 5]
    np.testing.assert_allclose(st.u_sequence[:, others], healthy.u_sequence[:, others], atol=1e-12)
    assert np.array_equal(st.u0, st.u_sequence[0])
    # the memory keeps how much of joint 2's plan is left: a second failure shifts further
    st2 = failing.step(1.0 + 5 * DT, x, ref, st.memory)
    np.testing.assert_array_equal(st2.u_sequence[:N - 5, 2], good.u_sequence[5:, 2])
    np.testing.assert_array_equal(st2.u_sequence[N - 5:, 2], np.zeros(5))
    # once it is used up: joint 2's unconstrained gain, clipped
    st3 = failing.step(1.0 + N * DT, x, ref, st2.memory)
    assert st3.fallbacks == ((2, "fallback-gain", "iteration-limit, then daqp iteration-limit"),)
    np.testing.assert_allclose(st3.u_sequence[:, 2],
                               np.clip(daqp.unconstrained(x, ref)[:, 2], -4, 4), atol=1e-12)
    # with no memory at all, straight to the gain
    st4 = failing.step(0.0, x, ref, None)
    assert st4.status == "fallback-gain"
    for s in (st, st2, st3, st4):
        assert np.all(np.isfinite(s.u_sequence)) and np.all(np.abs(s.u_sequence) <= 4.0)
    counts: dict[str, int] = {}
    for s in (st, st2, st3, st4):
        count_fallbacks(counts, s)
    assert counts == {"joint 2 fallback-shifted: iteration-limit, then daqp iteration-limit": 2,
                      "joint 2 fallback-gain: iteration-limit, then daqp iteration-limit": 2}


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
    bad_joints = {"x0-angle": [3], "x0-velocity": [0], "ref-row0": [5], "ref-last": [1],
                  "time": list(range(6))}[where]
    assert [j for j, path, _why in st.fallbacks] == bad_joints
    assert all(path == "invalid-input" for _j, path, _why in st.fallbacks)


@pytest.mark.parametrize("solver", ["daqp", "osqp"])
def test_warm_start_gives_the_same_answer(solver: str, daqp: Mpc, osqp: Mpc) -> None:
    mpc = daqp if solver == "daqp" else osqp
    tol = 1e-10  # OSQP's too: its answer is certified, then exact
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


def test_a_memory_from_a_later_time_is_no_warm_start(daqp: Mpc) -> None:
    """A loop started again with the last run's memory (time set back): the step starts
    cold, as with none, instead of from an active set made for another state."""
    states = closed_loop_states(daqp, lambda t: hold_reference(np.array([5.5, -5, 4.5, -4, 3.5, -3])),
                                np.zeros((6, 2)), 40)
    memory = None
    for t, x, ref in states:
        memory = daqp.step(t, x, ref, memory).memory
    t0, x0, ref0 = states[0]
    stale = daqp.step(t0, x0, ref0, memory)
    cold = daqp.step(t0, x0, ref0, None)
    assert stale.detail == cold.detail
    np.testing.assert_array_equal(stale.u_sequence, cold.u_sequence)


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
