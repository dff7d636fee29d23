"""What a lab run's sim twin replays of the run's timing, and where the run measures it."""

import json

import pytest

from nmpc_testbed.config.profiles import apply_overrides
from nmpc_testbed.experiments import catalog
from nmpc_testbed.experiments.catalog import EMPTY_PROFILE
from nmpc_testbed.experiments.labrun import loop_report, twin_timing
from nmpc_testbed.nodes.controller import CONTROLLER_COLUMNS
from nmpc_testbed.nodes.log import Log


def _case(**sets):
    p = apply_overrides(EMPTY_PROFILE, {k.replace("__", "."): v for k, v in sets.items()})
    return catalog.cases(catalog.experiment("sine"), base_profile=p, duration_s=5.0,
                         controllers=("mpc",))[0]


def _metrics(folder, loop):
    (folder / "metrics.json").write_text(json.dumps({"extra": {"loop": loop}}))


def test_a_twin_replays_the_runs_medians(tmp_path):
    case = _case(forward__delay_ms=100, backward__delay_ms=100)
    _metrics(tmp_path, {"robot_state_age_ms": {"p50": 1.2}, "sample_lead_ms": {"p50": 2.9},
                        "backward_delay_ms": {"p50": 100.25}, "overhead_ms": {"p50": 0.7}})
    t = twin_timing(tmp_path, case)
    assert t["robot_state_age_s"] == pytest.approx(0.0012)
    assert t["sample_lead_s"] == pytest.approx(0.0029)
    # backward: the states' age beyond the configured 100 ms; forward: the rest of the
    # overhead (the controller's answer, the stacks, the plant's apply)
    assert t["transit_s"] == pytest.approx((0.00045, 0.00025))


def test_a_twin_takes_the_mean_age_within_a_tick_where_the_run_logged_it(tmp_path):
    case = _case()
    _metrics(tmp_path, {"robot_state_age_ms": {"p50": 0.3, "mean_in_tick": 1.1}})
    assert twin_timing(tmp_path, case)["robot_state_age_s"] == pytest.approx(0.0011)


def test_a_twin_takes_no_transit_from_a_random_delay_and_nothing_from_no_metrics(tmp_path):
    case = _case(forward__delay_ms=100, forward__jitter_ms=10)
    _metrics(tmp_path, {"robot_state_age_ms": {"p50": 3.5}, "backward_delay_ms": {"p50": 0.3},
                        "overhead_ms": {"p50": 0.7}})
    t = twin_timing(tmp_path, case)
    assert t == {"robot_state_age_s": 0.002}  # within one tick; no lead measured, no transit
    assert twin_timing(tmp_path / "absent", case) == {}


def test_the_loop_report_says_how_long_before_the_marks_the_states_were_sampled(tmp_path):
    case = _case()
    t0 = 1_000_000_000_000
    log = Log(CONTROLLER_COLUMNS, tmp_path / "controller.csv")
    for k in range(1, 20):
        sample = t0 + k * 50_000_000 - 2_600_000  # 2.6 ms before each mark
        log.append(sample + 300_000, sample + 400_000, sample, 0.0003, 0.0, 50.0, 0,
                   [0.0] * 6, [0.0] * 6, [0.0] * 6, [0.0] * 6, [0.0] * 6, 0)
    log.close()
    report = loop_report(tmp_path, case, t0)
    assert report["sample_lead_ms"]["p50"] == pytest.approx(2.6)
    assert "sample_lead_ms" not in loop_report(tmp_path, case)  # without t0, none

