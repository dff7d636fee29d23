"""The age of the robot's state at the plant's sample, from the mock's trace and the plant log."""

import numpy as np
import pytest

from nmpc_testbed.experiments import catalog
from nmpc_testbed.experiments.catalog import EMPTY_PROFILE
from nmpc_testbed.experiments.labrun import loop_report, robot_state_age_ms
from nmpc_testbed.nodes.client import TICK_COLUMNS
from nmpc_testbed.nodes.log import Log
from nmpc_testbed.robot.urmock.trace import TraceWriter


def _logs(folder, n_ticks: int) -> tuple[list[float], Log]:
    """The mock ticks every 2 ms from t = 10 s (monotonic 5 s + ...); the plant samples
    0.7 ms after each tick and reads that tick's state, except every third sample, which
    sees the tick before (a stream packet that had not arrived yet: 2.7 ms old). Returns
    the ages and the plant log, still open."""
    trace = TraceWriter(folder / "robot-trace.csv")
    ticks = [(10.0 + 0.002 * k, 5_000_000_000 + 2_000_000 * k) for k in range(n_ticks)]
    for robot_t, mono in ticks:
        trace.add(robot_t, mono, [0.0] * 6, [0.0] * 6)
    trace.close()
    plant = Log(TICK_COLUMNS, folder / "plant.csv")
    expected = []
    for k in range(1, n_ticks):
        seen = k - 1 if k % 3 == 0 else k
        sampled = ticks[k][1] + 700_000
        plant.append(0, sampled, ticks[seen][0], [0.0] * 6, [0.0] * 6, [0.0] * 6, 0, 0, 0)
        expected.append((sampled - ticks[seen][1]) / 1e6)
    return expected, plant


def test_each_sample_is_matched_to_the_robot_tick_that_made_it(tmp_path):
    expected, plant = _logs(tmp_path, 50)
    # A tick without a state (the robot was lost) is left out.
    plant.append(0, 5_000_000_000 + 2_000_000 * 49 + 900_000, float("nan"), [0.0] * 6,
                 [0.0] * 6, [0.0] * 6, 1, 0, 0)
    plant.close()

    age = robot_state_age_ms(tmp_path)
    assert age is not None
    np.testing.assert_allclose(age, expected, atol=1e-6)
    assert set(np.round(age, 3)) == {0.7, 2.7}


def test_the_loop_report_has_the_mean_age_within_one_tick(tmp_path):
    """The sim models one age within a tick (a lab run's twin takes this mean): 2.7 ms
    counts as 2.0."""
    _, plant = _logs(tmp_path, 31)
    plant.close()
    case = catalog.cases(catalog.experiment("sine"), base_profile=EMPTY_PROFILE,
                         duration_s=5.0, controllers=("mpc",))[0]
    age = loop_report(tmp_path, case)["robot_state_age_ms"]
    assert age["p50"] == pytest.approx(0.7)
    assert age["mean_in_tick"] == pytest.approx((20 * 0.7 + 10 * 2.0) / 30)


def test_no_trace_no_age(tmp_path):
    Log(TICK_COLUMNS, tmp_path / "plant.csv").close()
    assert robot_state_age_ms(tmp_path) is None
