"""The PID baseline: its law, anti-windup, real elapsed time, and that the tuned gains track."""

from __future__ import annotations

import numpy as np
import pytest

from nmpc_testbed.control.model import JointModel, propagate
from nmpc_testbed.control.pid import PID_GAINS, Pid, PidGains, PidMemory

N = 30


def ref_at(q_rad: float | np.ndarray, qd_rad_s: float | np.ndarray = 0.0, rows: int = N + 1) -> np.ndarray:
    ref = np.zeros((rows, 6, 2))
    ref[:, :, 0] = q_rad
    ref[:, :, 1] = qd_rad_s
    return ref


def run_step_response(pid: Pid, target: float, duration_s: float, block_until_s: float = 0.0,
                      memory: PidMemory | None = None,
                      tick_s: float = 0.002) -> tuple[np.ndarray, np.ndarray, list]:
    """PID at its dt on the exact plant at 500 Hz, no delay, from rest at 0. While
    t < block_until_s the joint is held still (a blocked arm). Returns (t, q of joint 0,
    memories)."""
    per = round(pid.dt_s / tick_s)
    q, qd = np.zeros(6), np.zeros(6)
    u = np.zeros(6)
    ts, qs, memories = [], [], []
    for k in range(round(duration_s / tick_s)):
        t = k * tick_s
        if k % per == 0:
            st = pid.step(t, np.column_stack([q, qd]), ref_at(target), memory)
            memory = st.memory
            memories.append(memory)
            u = st.u0
        if t < block_until_s:
            qd = np.zeros(6)
        else:
            q, qd = propagate(q, qd, u, tick_s)
        ts.append(t)
        qs.append(q[0])
    return np.array(ts), np.array(qs), memories


def test_law_without_integral_on_the_first_call() -> None:
    pid = Pid.build(JointModel(), 0.05, gains=PidGains(kp=2.0, ki=5.0, kd=0.5))
    x0 = np.column_stack([np.full(6, 0.1), np.full(6, 0.2)])
    ref = ref_at(0.3, 0.4)
    st = pid.step(10.0, x0, ref, None)
    # e = 0.2, de = 0.2; no time has elapsed yet, so no integral
    np.testing.assert_allclose(st.u0, 2.0 * 0.2 + 0.5 * 0.2)
    assert st.status == "optimal"
    assert st.u_sequence.shape == (N, 6) and np.all(st.u_sequence == st.u0)
    assert isinstance(st.memory, PidMemory) and st.memory.t_s == 10.0


def test_integral_advances_with_the_real_elapsed_time() -> None:
    pid = Pid.build(JointModel(), 0.05, gains=PidGains(kp=0.0, ki=1.0, kd=0.0))
    x0 = np.zeros((6, 2))
    ref = ref_at(0.5)
    first = pid.step(1.0, x0, ref, None)
    late = pid.step(1.2, x0, ref, first.memory)  # 200 ms later, not the nominal 50 ms
    np.testing.assert_allclose(late.memory.integral, 0.5 * 0.2)
    np.testing.assert_allclose(late.u0, 0.5 * 0.2)
    same_time = pid.step(1.2, x0, ref, late.memory)  # no time: no integration
    np.testing.assert_allclose(same_time.memory.integral, 0.5 * 0.2)
    backwards = pid.step(1.1, x0, ref, late.memory)  # a clock step back integrates nothing
    np.testing.assert_allclose(backwards.memory.integral, 0.5 * 0.2)


def test_no_derivative_kick_on_a_reference_step() -> None:
    pid = Pid.build(JointModel(), 0.05, gains=PidGains(kp=1.0, ki=0.0, kd=3.0))
    x0 = np.zeros((6, 2))
    before = pid.step(0.0, x0, ref_at(0.0), None)
    after = pid.step(0.05, x0, ref_at(1.0), before.memory)
    # the angle target jumped by 1 rad; only the proportional term reacts
    np.testing.assert_allclose(after.u0, 1.0)


def test_output_is_clipped_to_the_acceleration_bound() -> None:
    pid = Pid.build(JointModel(), 0.05)
    targets = np.array([10.0, -10.0, 0.01, 0.0, 5.0, -0.02])
    st = pid.step(0.0, np.zeros((6, 2)), ref_at(targets), None)
    assert st.u0[0] == 4.0 and st.u0[1] == -4.0 and st.u0[4] == 4.0
    assert np.all(np.abs(st.u0) <= 4.0)


def test_no_windup_while_saturated() -> None:
    pid = Pid.build(JointModel(), 0.05)
    # A blocked arm for 3 s with a 2 rad error: the output is saturated the whole time,
    # and the clamping keeps the integral where it was.
    _t, _q, memories = run_step_response(pid, 2.0, duration_s=3.0, block_until_s=3.0)
    assert all(np.all(m.integral == 0.0) for m in memories)


def test_anti_windup_makes_a_blocked_start_behave_like_a_free_one() -> None:
    pid = Pid.build(JointModel(), 0.05)
    # Held still for 3 s with a 2 rad error, then released: with the integral clamped
    # the arm moves exactly as if the step had come at the release.
    t, q_blocked, _ = run_step_response(pid, 2.0, duration_s=9.0, block_until_s=3.0)
    _t, q_free, _ = run_step_response(pid, 2.0, duration_s=6.0)
    after = t >= 3.0
    np.testing.assert_allclose(q_blocked[after], q_free, atol=1e-9)
    assert abs(q_blocked[-1] - 2.0) < 0.01
    # What integrating through the block would have left (2 rad x 3 s), released at once:
    # the extra overshoot the clamping avoids.
    wound = PidMemory(t_s=-pid.dt_s, integral=np.full(6, 2.0 * 3.0))
    _t, q_wound, _ = run_step_response(pid, 2.0, duration_s=6.0, memory=wound)
    assert q_wound.max() - q_free.max() > 0.1


def test_fair_gains_track_a_step_and_a_sine_without_delay() -> None:
    pid = Pid.build(JointModel(), 0.05)
    assert pid.gains == PID_GAINS
    t, q, _ = run_step_response(pid, 1.0, duration_s=6.0)
    assert q.max() < 1.0 * 1.1  # overshoot below 10 % (6.5 % with PID_GAINS)
    settled = t[np.abs(q - 1.0) > 0.02].max()
    assert settled < 2.0  # within 2 % of the target after 2 s (1.33 s with PID_GAINS)
    # a 1 rad, 6 s sine, as in the experiments: tracking error a few hundredths of a rad
    tick = 0.002
    per = round(pid.dt_s / tick)
    w = 2 * np.pi / 6.0
    qs, qds = np.zeros(6), np.zeros(6)
    memory = None
    u = np.zeros(6)
    errors = []
    for k in range(round(12.0 / tick)):
        tk = k * tick
        if k % per == 0:
            st = pid.step(tk, np.column_stack([qs, qds]), ref_at(np.sin(w * tk), w * np.cos(w * tk)),
                          memory)
            memory, u = st.memory, st.u0
        qs, qds = propagate(qs, qds, u, tick)
        if tk > 6.0:
            errors.append(abs(qs[0] - np.sin(w * (tk + tick))))
    assert max(errors) < 0.05


@pytest.mark.parametrize("where", ["x0", "ref", "time"])
def test_non_finite_input_gives_zeros_and_keeps_the_integral(where: str) -> None:
    pid = Pid.build(JointModel(), 0.05)
    memory = PidMemory(t_s=0.0, integral=np.full(6, 0.3))
    x0, ref, t = np.zeros((6, 2)), ref_at(1.0), 0.05
    if where == "x0":
        x0[2, 1] = np.nan
    elif where == "ref":
        ref[0, 4, 0] = np.inf
    else:
        t = float("nan")
    st = pid.step(t, x0, ref, memory)
    assert st.status == "invalid-input"
    assert np.array_equal(st.u0, np.zeros(6))
    assert st.memory is memory


def test_only_the_first_reference_row_matters() -> None:
    pid = Pid.build(JointModel(), 0.05)
    ref = ref_at(0.5)
    other = ref.copy()
    other[1:] = np.nan  # the preview is ignored, even when it is garbage
    a = pid.step(0.0, np.zeros((6, 2)), ref, None)
    b = pid.step(0.0, np.zeros((6, 2)), other, None)
    np.testing.assert_array_equal(a.u0, b.u0)
    c = pid.step(0.0, np.zeros((6, 2)), ref[:1], None)  # a single row is enough
    np.testing.assert_array_equal(a.u0, c.u0)


@pytest.mark.parametrize(("kwargs", "match"), [
    ({"gains": PidGains(kp=-1.0, ki=0.0, kd=0.0)}, "kp"),
    ({"gains": PidGains(kp=1.0, ki=float("nan"), kd=0.0)}, "ki"),
    ({"dt_s": 0.0}, "dt_s"),
    ({"horizon": 0}, "horizon"),
])
def test_build_rejects_bad_settings(kwargs: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        Pid.build(JointModel(), **({"dt_s": 0.05} | kwargs))
