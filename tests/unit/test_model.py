"""The plant model: exact zero-order hold of the double integrator."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.linalg import expm

from nmpc_testbed.control.model import UR5E, JointModel, discretize, propagate


@pytest.mark.parametrize("dt_s", [0.002, 0.02, 0.05, 0.1, 1.0])
def test_zoh_matches_matrix_exponential(dt_s: float) -> None:
    model = JointModel()
    # exp([[A, B], [0, 0]] dt) = [[Ad, Bd], [0, I]]
    aug = np.zeros((3, 3))
    aug[:2, :2] = model.a
    aug[:2, 2:] = model.b
    e = expm(aug * dt_s)
    dm = discretize(model, dt_s)
    np.testing.assert_allclose(dm.a, e[:2, :2], rtol=0, atol=1e-14)
    np.testing.assert_allclose(dm.b, e[:2, 2:], rtol=0, atol=1e-14)
    assert dm.dt_s == dt_s
    assert dm.limits == UR5E


def test_propagate_is_the_discrete_step() -> None:
    rng = np.random.default_rng(1)
    dm = discretize(JointModel(), 0.05)
    for _ in range(20):
        q, qd, u = rng.normal(size=3)
        q1, qd1 = propagate(q, qd, u, 0.05)
        expected = dm.a @ np.array([q, qd]) + dm.b[:, 0] * u
        np.testing.assert_allclose([q1, qd1], expected, atol=1e-14)


def test_propagate_composes_over_substeps() -> None:
    # 25 robot ticks of 2 ms under a held input equal one 50 ms step: what lets the
    # controller's model and the 500 Hz plant agree exactly.
    q, qd = np.array([0.3, -1.0]), np.array([0.5, 2.0])
    u = np.array([-4.0, 1.5])
    qs, qds = q, qd
    for _ in range(25):
        qs, qds = propagate(qs, qds, u, 0.002)
    q1, qd1 = propagate(q, qd, u, 0.05)
    np.testing.assert_allclose(qs, q1, atol=1e-13)
    np.testing.assert_allclose(qds, qd1, atol=1e-13)


def test_ur5e_bounds_are_the_papers() -> None:
    assert (UR5E.q_max_rad, UR5E.qd_max_rad_s, UR5E.u_max_rad_s2) == (6.0, 3.14, 4.0)


@pytest.mark.parametrize("dt_s", [0.0, -0.05])
def test_discretize_rejects_non_positive_dt(dt_s: float) -> None:
    with pytest.raises(ValueError, match="dt_s"):
        discretize(JointModel(), dt_s)
