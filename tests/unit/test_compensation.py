"""Compensation: state prediction, what the plant applied, what the actuator picks."""

from __future__ import annotations

import numpy as np
import pytest

from nmpc_testbed.control.compensation import (
    InputHistory,
    predict_state,
    select_input,
    step_index,
)
from nmpc_testbed.control.model import propagate


def u(value: float) -> np.ndarray:
    return np.full(6, float(value))


def fine_plant(x: np.ndarray, t_from: float, t_to: float, u_at, tick: float = 1e-4) -> np.ndarray:
    """Reference: hold ``u_at(t)`` over ticks of ``tick`` (exact within each tick)."""
    q, qd = x[:, 0].copy(), x[:, 1].copy()
    n = round((t_to - t_from) / tick)
    for k in range(n):
        q, qd = propagate(q, qd, u_at(t_from + (k + 0.5) * tick), tick)
    return np.column_stack([q, qd])


def test_predict_state_is_exact_piecewise_propagation() -> None:
    rng = np.random.default_rng(0)
    x = np.column_stack([rng.normal(size=6), rng.normal(size=6)])
    starts = [0.0, 0.013, 0.05, 0.0625, 0.1]
    values = [rng.uniform(-4, 4, 6) for _ in starts]
    segments = list(zip(starts, values, strict=True))

    def u_at(t: float) -> np.ndarray:
        active = [v for s, v in segments if s <= t]
        return active[-1] if active else np.zeros(6)

    got = predict_state(x, 0.0, 0.125, segments)
    # the ticks hit every segment start exactly, so the reference is exact too
    np.testing.assert_allclose(got, fine_plant(x, 0.0, 0.125, u_at, tick=5e-4), atol=1e-12)


def test_predict_state_uses_zero_before_the_first_segment_and_ignores_later_ones() -> None:
    x = np.column_stack([np.zeros(6), np.ones(6)])
    got = predict_state(x, 0.0, 0.1, [(0.05, u(2.0)), (0.2, u(-4.0))])
    q, qd = propagate(np.zeros(6), np.ones(6), np.zeros(6), 0.05)
    q, qd = propagate(q, qd, u(2.0), 0.05)
    np.testing.assert_allclose(got, np.column_stack([q, qd]), atol=1e-15)


def test_predict_state_starts_mid_segment() -> None:
    x = np.zeros((6, 2))
    got = predict_state(x, 0.3, 0.4, [(0.0, u(1.0)), (0.35, u(-1.0))])
    q, qd = propagate(np.zeros(6), np.zeros(6), u(1.0), 0.05)
    q, qd = propagate(q, qd, u(-1.0), 0.05)
    np.testing.assert_allclose(got, np.column_stack([q, qd]), atol=1e-15)


@pytest.mark.parametrize("t_to", [0.5, 0.4999])
def test_predict_state_backwards_or_zero_time_returns_x(t_to: float) -> None:
    x = np.arange(12.0).reshape(6, 2)
    got = predict_state(x, 0.5, t_to, [(0.0, u(3.0))])
    np.testing.assert_array_equal(got, x)
    assert got is not x


def test_predict_state_rejects_unsorted_segments() -> None:
    with pytest.raises(ValueError, match="sorted"):
        predict_state(np.zeros((6, 2)), 0.0, 1.0, [(0.5, u(1)), (0.2, u(2))])


def test_step_index_is_robust_at_exact_multiples() -> None:
    assert step_index(0.15, 0.0, 0.05) == 3  # 0.15 / 0.05 = 2.9999999999999996 in floats
    assert step_index(0.3, 0.1, 0.1) == 2
    assert step_index(0.1499, 0.0, 0.05) == 2
    assert step_index(-0.01, 0.0, 0.05) == -1


def test_select_input_edges() -> None:
    seq = np.arange(18.0).reshape(3, 6)
    u_now, k, valid = select_input(seq, 1.0, 0.05, 1.0)
    assert (k, valid) == (0, True) and np.array_equal(u_now, seq[0])
    u_now, k, valid = select_input(seq, 1.0, 0.05, 0.9)  # before the start: element 0
    assert (k, valid) == (0, True) and np.array_equal(u_now, seq[0])
    u_now, k, valid = select_input(seq, 1.0, 0.05, 1.1)  # exact multiple: element 2
    assert (k, valid) == (2, True) and np.array_equal(u_now, seq[2])
    u_now, k, valid = select_input(seq, 1.0, 0.05, 1.1499)
    assert (k, valid) == (2, True)
    u_now, k, valid = select_input(seq, 1.0, 0.05, 1.15)  # one past the end
    assert (k, valid) == (3, False) and np.array_equal(u_now, np.zeros(6))
    u_now, k, valid = select_input(seq[:1], 1.0, 0.05, 5.0)
    assert not valid and np.array_equal(u_now, np.zeros(6))


def test_history_hold_mode_applies_newest_u0_after_the_forward_delay() -> None:
    h = InputHistory()
    for i, t in enumerate([0.0, 0.05, 0.1]):
        seq = np.vstack([u(i + 1), u(99)])  # element 1 must never be used in hold mode
        h.record(t, t, 0.05, seq)
    segs = h.segments(0.0, 0.3, 0.1, use_sequence=False)
    starts = [s for s, _ in segs]
    values = [float(v[0]) for _, v in segs]
    assert starts == pytest.approx([0.0, 0.1, 0.15, 0.2])
    assert values == [0.0, 1.0, 2.0, 3.0]


def test_history_sequence_mode_steps_through_the_packet() -> None:
    h = InputHistory()
    h.record(0.0, 0.0, 0.05, np.vstack([u(1), u(2), u(3)]))
    segs = h.segments(0.0, 0.3, 0.02, use_sequence=True)
    starts = [s for s, _ in segs]
    values = [float(v[0]) for _, v in segs]
    # arrives at 0.02 (element 0 applies until 0.05), then 1, 2, then the plan runs out
    assert starts == pytest.approx([0.0, 0.02, 0.05, 0.1, 0.15])
    assert values == [0.0, 1.0, 2.0, 3.0, 0.0]


def test_history_sequence_mode_newer_packet_takes_over_mid_element() -> None:
    h = InputHistory()
    h.record(0.0, 0.0, 0.05, np.vstack([u(1), u(2), u(3)]))
    h.record(0.07, 0.05, 0.05, np.vstack([u(10), u(20)]))  # based on t = 0.05, sent late
    segs = h.segments(0.0, 0.2, 0.01, use_sequence=True)
    got = [(round(s, 6), float(v[0])) for s, v in segs]
    # second packet arrives at 0.08: its element floor((0.08 - 0.05) / 0.05) = 0, then 1 at 0.10
    assert got == [(0.0, 0.0), (0.01, 1.0), (0.05, 2.0), (0.08, 10.0), (0.1, 20.0), (0.15, 0.0)]


def test_history_segments_reproduce_the_delayed_plant() -> None:
    """The controller's view (history + prediction) equals a plant that applies each
    packet forward_delay after it was sent, for both modes."""
    rng = np.random.default_rng(5)
    for use_sequence in (False, True):
        h = InputHistory()
        packets = []
        for k in range(12):
            t = 0.05 * k
            seq = rng.uniform(-4, 4, (4, 6))
            h.record(t, t, 0.05, seq)
            packets.append((t, seq))
        fd = 0.07

        def u_at(tau: float, packets=packets, use_sequence=use_sequence, fd=fd) -> np.ndarray:
            arrived = [(t, s) for t, s in packets if t + fd <= tau]
            if not arrived:
                return np.zeros(6)
            t, s = arrived[-1]
            if not use_sequence:
                return s[0]
            _, _, valid = select_input(s, t, 0.05, tau)
            return select_input(s, t, 0.05, tau)[0] if valid else np.zeros(6)

        x = np.column_stack([rng.normal(size=6), rng.normal(size=6)])
        t_from, t_to = 0.12, 0.51
        got = predict_state(x, t_from, t_to, h.segments(t_from, t_to, fd, use_sequence))
        # every switch time is a multiple of 10 ms, so 1 ms ticks are exact
        np.testing.assert_allclose(got, fine_plant(x, t_from, t_to, u_at, tick=1e-3), atol=1e-10)


def test_history_before_anything_arrived_is_zero() -> None:
    h = InputHistory()
    assert [float(v[0]) for _, v in h.segments(0.0, 1.0, 0.1, False)] == [0.0]
    h.record(0.5, 0.5, 0.05, u(1)[None, :])
    segs = h.segments(0.0, 0.55, 0.1, False)
    assert [float(v[0]) for _, v in segs] == [0.0]


def test_prune_keeps_what_still_matters() -> None:
    h = InputHistory()
    for k in range(40):
        h.record(0.05 * k, 0.05 * k, 0.05, u(k)[None, :])
    before = h.segments(1.2, 1.9, 0.1, False)
    h.prune(1.1)  # exact for t_from - 0.1 >= 1.1
    assert len(h) < 40
    after = h.segments(1.2, 1.9, 0.1, False)
    assert [s for s, _ in after] == [s for s, _ in before]
    assert all(np.array_equal(a, b) for (_, a), (_, b) in zip(after, before, strict=True))
    h.prune(100.0)
    assert len(h) == 1  # the last packet may still be the one the plant holds


@pytest.mark.parametrize(("args", "match"), [
    ((0.0, 0.0, 0.05, np.zeros((3, 5))), "shape"),
    ((0.0, 0.0, 0.0, np.zeros((3, 6))), "dt_s"),
    ((float("nan"), 0.0, 0.05, np.zeros((3, 6))), "finite"),
])
def test_record_rejects_bad_packets(args: tuple, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        InputHistory().record(*args)


def test_record_rejects_time_going_backwards() -> None:
    h = InputHistory()
    h.record(1.0, 1.0, 0.05, np.zeros((1, 6)))
    with pytest.raises(ValueError, match="backwards"):
        h.record(0.9, 0.9, 0.05, np.zeros((1, 6)))


def test_recorded_sequences_are_copies() -> None:
    h = InputHistory()
    seq = np.ones((2, 6))
    h.record(0.0, 0.0, 0.05, seq)
    seq[:] = 7.0
    assert float(h.segments(0.0, 0.1, 0.0, False)[0][1][0]) == 1.0
