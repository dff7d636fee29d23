"""The sim mode: the real nodes and controller against modelled channels."""

from __future__ import annotations

import numpy as np
import pytest

from nmpc_testbed.config.profiles import apply_overrides, parse_profile
from nmpc_testbed.experiments import catalog
from nmpc_testbed.experiments.catalog import EMPTY_PROFILE
from nmpc_testbed.experiments.runner import score
from nmpc_testbed.experiments.simulate import simulate
from nmpc_testbed.motion.references import MultiStep, Sine
from nmpc_testbed.nodes.settings import LoopSettings


def profile(**sets):
    return apply_overrides(EMPTY_PROFILE, {k.replace("__", "."): v for k, v in sets.items()})


def rss(result, ref=None):
    return score(result.trace, ref or Sine()).rss_rad2


def test_deterministic_for_a_seed():
    p = profile(forward__delay_ms=50, forward__jitter_ms=10, forward__loss_pct=10, backward__loss_pct=10)
    a = simulate(Sine(), p, LoopSettings(), duration_s=5, seed=4)
    b = simulate(Sine(), p, LoopSettings(), duration_s=5, seed=4)
    c = simulate(Sine(), p, LoopSettings(), duration_s=5, seed=5)
    assert np.array_equal(a.trace.q_rad, b.trace.q_rad)
    assert a.counters == b.counters
    assert not np.array_equal(a.trace.q_rad, c.trace.q_rad)


@pytest.mark.parametrize("compensation, sets", [
    ("predict", {"forward__delay_ms": 100, "backward__delay_ms": 100}),
    ("buffers", {"forward__delay_ms": 40, "forward__jitter_ms": 30}),
    ("sequence", {"forward__delay_ms": 60, "forward__jitter_ms": 20, "forward__loss_pct": 20,
                  "backward__delay_ms": 30}),
    ("none", {"forward__loss_pct": 30, "backward__loss_pct": 30}),
])
def test_skipping_idle_ticks_changes_nothing(compensation, sets):
    p = profile(**sets)
    s = LoopSettings(compensation=compensation)
    a = simulate(MultiStep(), p, s, duration_s=8, seed=3)
    b = simulate(MultiStep(), p, s, duration_s=8, seed=3, skip_idle_ticks=False)
    assert np.allclose(a.trace.q_rad, b.trace.q_rad, atol=1e-6)
    assert np.array_equal(a.trace.stopped, b.trace.stopped)
    assert a.counters == b.counters


def test_trace_is_at_the_robot_rate_and_covers_the_run():
    r = simulate(Sine(), EMPTY_PROFILE, LoopSettings(), duration_s=3)
    assert r.trace.t_s[0] == 0.0 and r.trace.t_s[-1] == pytest.approx(3.0)
    assert np.allclose(np.diff(r.trace.t_s), 0.002)
    assert r.counters["controller_rejected"]["accepted_state"] > 3 / 0.05 * 0.9


def test_without_delay_mpc_tracks_the_sine_closely():
    r = simulate(Sine(), EMPTY_PROFILE, LoopSettings(), duration_s=12)
    assert rss(r) < 1e-4
    assert r.status_counts.get("optimal", 0) == sum(r.status_counts.values())


def test_predict_compensation_removes_backward_delay_not_forward():
    s = LoopSettings(compensation="predict")
    base = rss(simulate(Sine(), EMPTY_PROFILE, s, duration_s=12))
    backward = rss(simulate(Sine(), profile(backward__delay_ms=300), s, duration_s=12))
    forward = rss(simulate(Sine(), profile(forward__delay_ms=300), s, duration_s=12))
    plain = rss(simulate(Sine(), profile(backward__delay_ms=300), LoopSettings(compensation="none"),
                         duration_s=12))
    assert backward < 3 * base + 1e-6
    assert plain > 100 * backward
    assert forward > 100 * backward


def test_sequence_compensation_removes_constant_forward_delay():
    p = profile(forward__delay_ms=300)
    predict = rss(simulate(Sine(), p, LoopSettings(compensation="predict"), duration_s=12))
    seq = rss(simulate(Sine(), p, LoopSettings(compensation="sequence"), duration_s=12))
    assert seq < predict / 100


def test_buffers_are_the_papers_buffers_and_nothing_else():
    """``buffers`` keeps the newest timestamp at both ends and predicts nothing: under a
    constant delay (nothing arrives out of order) it moves exactly as the plain NCS;
    the backward delay stays in the loop (``predict`` takes it out); under jitter that
    reorders packets it acts on fewer of them than ``none``, which takes each."""
    back = profile(backward__delay_ms=300)
    buffers = simulate(Sine(), back, LoopSettings(compensation="buffers"), duration_s=12)
    plain = simulate(Sine(), back, LoopSettings(compensation="none"), duration_s=12)
    predict = simulate(Sine(), back, LoopSettings(compensation="predict"), duration_s=12)
    assert np.array_equal(buffers.trace.q_rad, plain.trace.q_rad)
    assert rss(buffers) > 100 * rss(predict)
    jitter = profile(forward__delay_ms=40, forward__jitter_ms=30, backward__delay_ms=40,
                     backward__jitter_ms=30)
    b = simulate(Sine(), jitter, LoopSettings(compensation="buffers"), duration_s=6, seed=2)
    n = simulate(Sine(), jitter, LoopSettings(compensation="none"), duration_s=6, seed=2)
    assert b.counters["plant_buffer"]["stale"] > 0 and b.counters["controller_buffer"]["stale"] > 0
    assert n.counters["plant_buffer"]["reordered"] > 0
    assert n.counters["plant_buffer"]["accepted"] > b.counters["plant_buffer"]["accepted"]


def test_cut_link_stops_the_robot_within_the_watchdog_and_it_resumes():
    p = parse_profile({"forward": {"delay_ms": 20}, "backward": {"delay_ms": 20},
                       "schedule": [{"at_s": 4.0, "forward": {"loss_pct": 100}},
                                    {"at_s": 7.0, "forward": {"loss_pct": 0}}]}, "cut.toml")
    s = LoopSettings()
    r = simulate(Sine(), p, s, duration_s=10)
    t, stopped = r.trace.t_s, r.trace.stopped
    first_stop = t[np.argmax(stopped)]
    # The last control that got through left at about 4.0 s and arrived 20 ms later.
    assert 4.0 + 0.02 < first_stop <= 4.0 + 0.02 + s.watchdog_s + 0.05
    assert stopped[(t > first_stop) & (t < 7.0)].all()
    qd = r.trace.qd_rad_s[:, 0]
    assert abs(qd[np.searchsorted(t, 6.9)]) < 1e-9  # at rest before the link comes back
    assert not stopped[t > 7.3].any()  # resumed
    assert r.counters["watchdog_trips"] == 1
    assert np.all(np.abs(r.trace.u_rad_s2) <= 4.0)


def test_corrupted_packets_are_rejected_by_their_mac():
    r = simulate(Sine(), profile(forward__corrupt_pct=20, backward__corrupt_pct=20), LoopSettings(),
                 duration_s=5, seed=1)
    assert r.counters["plant_rejected"]["bad_mac"] > 0
    assert r.counters["controller_rejected"]["bad_mac"] > 0
    corrupted = r.counters["channel_forward"]["corrupted"] + r.counters["channel_backward"]["corrupted"]
    rejected = sum(v for side in ("plant_rejected", "controller_rejected")
                   for k, v in r.counters[side].items() if not k.startswith("accepted"))
    # A flipped bit anywhere is caught (by the MAC, or earlier by the header checks);
    # at most the last tick's packets are still on their way when the run ends.
    assert corrupted - 2 <= rejected <= corrupted


def test_reordered_states_do_not_trigger_old_controls():
    r = simulate(Sine(), profile(backward__delay_ms=40, backward__jitter_ms=30), LoopSettings(),
                 duration_s=5, seed=2)
    stale = r.counters["controller_buffer"]["stale"]
    assert stale > 0
    assert len(r.controller_columns["t_recv_ns"]) == r.counters["controller_buffer"]["accepted"]


def test_catalog_case_names_are_unique_per_experiment():
    for exp in catalog.EXPERIMENTS.values():
        names = [c.name for c in catalog.cases(exp)]
        assert len(names) == len(set(names)), exp.name


def test_background_traffic_queues_the_loop_behind_it():
    from nmpc_testbed.config.profiles import load_profile
    from nmpc_testbed.core.errors import ProfileError

    p = load_profile("traffic-both-sides")
    r = simulate(Sine(), p, LoopSettings(watchdog_s=0.3), duration_s=6)
    ages = r.controller_columns["state_age_s"]
    assert np.median(ages) > 0.02 and np.percentile(ages, 99) > 0.08  # waited behind bursts
    assert r.counters["channel_forward"]["offered"] > 3000  # the bursts went through the queue
    tcp = parse_profile({"traffic": [{"name": "bulk", "kind": "tcp-bulk", "from": "ctl", "to": "plant"}]},
                        "tcp.toml")
    with pytest.raises(ProfileError) as e:
        simulate(Sine(), tcp, LoopSettings(), duration_s=1)
    assert e.value.field == "traffic[0].kind"


def _sent_and_true(age_s: float):
    """Each state the controller got (from 50 ms into the motion) beside the robot's own
    trace at the sample time, one tick before it, and its velocity there."""
    r = simulate(Sine(), EMPTY_PROFILE, LoopSettings(), duration_s=3, robot_state_age_s=age_s)
    c, tr = r.controller_columns, r.trace
    sample_s = c["sample_time_ns"] / 1e9
    keep = sample_s >= 0.05
    i = np.searchsorted(tr.t_s, sample_s[keep] - 1e-9)  # the tick the sample was taken at
    assert np.allclose(tr.t_s[i], sample_s[keep])
    return c["q_rad_0"][keep], tr.q_rad[i, 0], tr.q_rad[i - 1, 0], tr.qd_rad_s[i, 0]


def test_the_state_the_plant_samples_is_as_old_as_the_robots_stream_makes_it():
    sent, at_sample, tick_before, qd = _sent_and_true(0.0)
    assert np.array_equal(sent, at_sample)
    sent, at_sample, tick_before, qd = _sent_and_true(0.002)  # a whole tick: the one before
    assert np.allclose(sent, tick_before, atol=1e-12)
    # The default: half a tick, between the two, and what it lacks is the motion of 1 ms.
    sent, at_sample, tick_before, qd = _sent_and_true(0.001)
    moving = np.abs(qd) > 0.1
    assert moving.sum() > 20
    lo, hi = np.minimum(at_sample, tick_before), np.maximum(at_sample, tick_before)
    assert np.all((sent[moving] > lo[moving]) & (sent[moving] < hi[moving]))
    assert np.allclose(at_sample - sent, 0.001 * qd, atol=1e-5)


def test_a_state_age_beyond_one_robot_tick_is_refused():
    with pytest.raises(ValueError, match="robot_state_age_s"):
        simulate(Sine(), EMPTY_PROFILE, LoopSettings(), duration_s=1, robot_state_age_s=0.003)


def test_hold_makes_the_mpc_lag_the_sine_and_leaves_the_pid_as_it_was():
    """The paper's persistent phase shift (Fig. 6) comes with a controller that does not
    know the motion ahead: under 100/100 ms the MPC with ``hold`` lags by hundreds of ms,
    with ``preview`` it does not lag. A PID reads the first row only: the same run."""
    from nmpc_testbed.experiments.metrics import phase_lag_s

    p = profile(forward__delay_ms=100, backward__delay_ms=100)

    def lag(r):
        tr = r.trace
        return phase_lag_s(tr.t_s, tr.q_rad[:, 0], tr.q_ref_rad[:, 0], 6.0)

    preview = simulate(Sine(), p, LoopSettings(compensation="predict"), duration_s=12)
    hold = simulate(Sine(), p, LoopSettings(compensation="predict", reference="hold"), duration_s=12)
    assert lag(preview) < 0.05 and lag(hold) > 0.2
    pid = [simulate(Sine(), p, LoopSettings(controller="pid", compensation="none", reference=m),
                    duration_s=6) for m in ("preview", "hold")]
    assert np.array_equal(pid[0].trace.q_rad, pid[1].trace.q_rad)


def test_loop_packets_lose_the_same_with_or_without_background_traffic():
    """Paired draws: other traffic on a channel does not move the loop's fates."""
    quiet = parse_profile({"forward": {"loss_pct": 20, "delay_ms": 10},
                           "backward": {"loss_pct": 20, "delay_ms": 10}}, "<quiet>")
    busy = parse_profile({"forward": {"loss_pct": 20, "delay_ms": 10},
                          "backward": {"loss_pct": 20, "delay_ms": 10},
                          "traffic": [{"name": "bg", "kind": "udp-poisson", "from": "ctl",
                                       "to": "plant", "rate_pps": 800, "size_bytes": 200},
                                      {"name": "bg2", "kind": "udp-cbr", "from": "plant",
                                       "to": "ctl", "rate_pps": 300, "size_bytes": 100}]},
                         "<busy>")
    a = simulate(Sine(), quiet, LoopSettings(), duration_s=4, seed=9)
    b = simulate(Sine(), busy, LoopSettings(), duration_s=4, seed=9)
    assert b.counters["channel_forward"]["offered"] > 3 * a.counters["channel_forward"]["offered"]
    for d in ("forward", "backward"):
        assert a.fates[d] and [f[:4] for f in a.fates[d]] == [f[:4] for f in b.fates[d]]
        assert 0 < sum(f[3] == 0 for f in a.fates[d]) < len(a.fates[d])
    assert np.array_equal(a.trace.q_rad, b.trace.q_rad)


def test_measured_profiles_run_in_sim():
    from nmpc_testbed.config.profiles import load_profile

    for name in ("5g-urllc-mmw", "5g-mmw-cloud-trace"):
        r = simulate(Sine(), load_profile(name), LoopSettings(), duration_s=3, seed=1)
        assert rss(r) < 1e-3, name
        assert not r.trace.stopped.any()
        rtt_ms = r.clock["rtt_median_s"] * 1e3
        assert (1.0 < rtt_ms < 3.5) if name == "5g-urllc-mmw" else (7.0 < rtt_ms < 42.0)


def test_a_queue_limit_left_unset_is_the_lab_engines_one():
    """The sim sizes an unset queue as both engines do (network.limits): 300 ms of delay
    under 5,000 pps of background traffic holds 1,500 packets, more than netem's default
    1,000, and drops none; the same profile with limit_packets = 1000 drops."""
    def busy(**forward):
        return parse_profile({"forward": {"delay_ms": 300, **forward},
                              "traffic": [{"name": "bg", "kind": "udp-cbr", "from": "ctl",
                                           "to": "plant", "rate_pps": 5000,
                                           "size_bytes": 100}]}, "<busy>")

    auto = simulate(Sine(), busy(), LoopSettings(), duration_s=1.5, seed=1)
    assert auto.counters["channel_forward"]["dropped_limit"] == 0
    fixed = simulate(Sine(), busy(limit_packets=1000), LoopSettings(), duration_s=1.5, seed=1)
    assert fixed.counters["channel_forward"]["dropped_limit"] > 0


def test_a_twin_samples_ahead_of_the_marks_and_adds_the_hosts_transit():
    """A lab run's twin: the plant samples 3 ms before each mark of the motion's time, and
    every packet takes 0.4 ms more forward and 0.3 ms more backward than the channel."""
    r = simulate(Sine(), EMPTY_PROFILE, LoopSettings(), duration_s=2, sample_lead_s=0.003,
                 transit_s=(0.0004, 0.0003))
    c, tr = r.controller_columns, r.trace
    period_ns = 50_000_000
    lead_ns = (3_000_000 - c["sample_time_ns"].astype(np.int64)) % period_ns
    assert np.all(lead_ns == 3_000_000)
    np.testing.assert_allclose(c["state_age_s"], 0.0003, atol=1e-9)
    # The trace is on the motion's time: from 0 to the end, a tick apart.
    assert tr.t_s[0] >= 0.0 and tr.t_s[0] < 0.002
    assert abs(tr.t_s[-1] - 2.0) < 0.002
    np.testing.assert_allclose(np.diff(tr.t_s), 0.002, atol=1e-9)
    # A control acts no sooner than both transits after the state it came from.
    applied = tr.control_age_s[np.isfinite(tr.control_age_s)]
    assert applied.size and applied.min() >= 0.0007 - 1e-9


def test_without_the_hosts_timing_a_twin_is_the_plain_sim():
    a = simulate(Sine(), EMPTY_PROFILE, LoopSettings(), duration_s=2)
    b = simulate(Sine(), EMPTY_PROFILE, LoopSettings(), duration_s=2, sample_lead_s=0.0,
                 transit_s=(0.0, 0.0))
    assert np.array_equal(a.trace.t_s, b.trace.t_s)
    assert np.array_equal(a.trace.q_rad, b.trace.q_rad)


@pytest.mark.parametrize("kwargs, field", [
    ({"sample_lead_s": 0.05}, "sample_lead_s"),
    ({"sample_lead_s": -0.001}, "sample_lead_s"),
    ({"transit_s": (0.001,)}, "transit_s"),
    ({"transit_s": (-0.001, 0.0)}, "transit_s"),
])
def test_a_twin_timing_out_of_range_is_refused(kwargs, field):
    with pytest.raises(ValueError, match=field):
        simulate(Sine(), EMPTY_PROFILE, LoopSettings(), duration_s=1, **kwargs)
