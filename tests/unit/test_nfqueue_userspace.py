"""The NFQUEUE engine's parts that need no root: what it refuses, its rules, its codec."""

from __future__ import annotations

import struct
from pathlib import Path

import pytest
from hypothesis import given
from hypothesis import strategies as st

from nmpc_testbed.errors import LabError, ProfileError
from nmpc_testbed.lab import nfqueue as nq
from nmpc_testbed.lab import userspace as us
from nmpc_testbed.lab.shaping import Ports, ShapingEngine, auto_limit_packets
from nmpc_testbed.profiles import (
    GilbertElliottLoss,
    Impairment,
    MarkovLoss,
    RandomLoss,
    load_profile,
    parse_profile,
)

PORTS = Ports(testbed="nt", switch_netns="nt-sw", bridge="nt-br", forward_port="nt-plant",
              backward_port="nt-ctl", state_dir=Path("/run/nmpc-testbed/nt.d"))


def test_it_is_a_shaping_engine():
    assert isinstance(us.UserspaceEngine(), ShapingEngine)
    assert us.UserspaceEngine.name == "userspace"


def test_check_refuses_a_path_it_does_not_know_naming_the_field():
    with pytest.raises(ProfileError) as e:
        us.UserspaceEngine().check(Impairment(), Impairment(path="sideways"), "profiles/x.toml")
    assert (e.value.source, e.value.field) == ("profiles/x.toml", "backward.path")


def test_check_accepts_everything_netem_has():
    profile = parse_profile({
        "forward": {"delay_ms": 50, "jitter_ms": 5, "distribution": "pareto",
                    "delay_correlation_pct": 20, "loss": {"model": "gemodel", "p_pct": 1},
                    "reorder_pct": 10, "reorder_gap": 3, "corrupt_pct": 1, "rate_mbit": 10,
                    "limit_packets": 5000, "duplicate_pct": 2},
        "backward": {"delay_ms": 200, "loss": {"model": "state", "p13_pct": 2},
                     "path": "ingress"},
    }, "<test>")
    engine = us.UserspaceEngine()
    engine.check(profile.forward, profile.backward, profile.source)
    lines = engine.plan(PORTS, profile.forward, profile.backward, seed=7)
    assert any("seed 14" in x and x.startswith("forward: queue 1") for x in lines)
    assert any("seed 15" in x and x.startswith("backward: queue 2") for x in lines)


def test_every_shipped_profile_fits():
    paths = sorted(Path(__file__).resolve().parents[2].glob("profiles/*.toml"))
    assert paths
    for path in paths:
        p = load_profile(path)
        us.UserspaceEngine().check(p.forward, p.backward, p.source)


def test_rules_queue_by_the_port_a_packet_leaves_by_and_never_bypass():
    specs = us.rule_specs(PORTS)
    assert specs == [
        f"-A {us.CHAIN} -m physdev --physdev-out nt-plant --physdev-is-bridged "
        "-j NFQUEUE --queue-num 1",
        f"-A {us.CHAIN} -m physdev --physdev-out nt-ctl --physdev-is-bridged "
        "-j NFQUEUE --queue-num 2",
    ]
    assert not any("bypass" in s for s in specs)
    ingress = us.rule_specs(PORTS, {"forward": "ingress", "backward": "egress"})
    assert ingress[0] == (f"-A {us.CHAIN} -m physdev --physdev-in nt-ctl --physdev-is-bridged "
                          "-j NFQUEUE --queue-num 1")
    assert ingress[1] == specs[1]
    script = us._restore_script(PORTS)
    assert script.startswith("*filter\n:NMPC-USERSPACE - [0:0]\n") and script.endswith("COMMIT\n")


def test_plan_names_every_rule_the_consumer_and_its_records():
    lines = us.UserspaceEngine().plan(PORTS, Impairment(delay_s=0.1), Impairment(delay_s=0.2))
    text = "\n".join(lines)
    for tool in ("iptables-nft", "ip6tables-nft"):
        assert f"netns nt-sw: {tool} -I FORWARD 1 -j {us.CHAIN}" in text
    assert "/run/nmpc-testbed/nt.d/userspace.pid" in text and "userspace.sock" in text
    assert "random, recorded at apply" in text


def test_limit_defaults_to_the_shared_formula_and_kernel_queue_is_larger():
    imp = Impairment(delay_s=0.2)
    assert us.limit_packets(imp) == auto_limit_packets(imp) == 6000
    assert us.limit_packets(Impairment(delay_s=0.2, limit_packets=50)) == 50
    assert us.kernel_queue_maxlen(6000) > 6000


def test_direction_seeds_differ_and_repeat():
    assert us.direction_seed(5, "forward") != us.direction_seed(5, "backward")
    assert us.direction_seed(5, "forward") == us.direction_seed(5, "forward")
    assert us.direction_seed(5, "backward") != us.direction_seed(6, "forward")


def test_lazy_reading_only_when_no_packet_can_be_due_soon():
    assert us.min_hold_s(Impairment(delay_s=0.1)) == 0.1
    assert us.min_hold_s(Impairment(delay_s=0.1, jitter_s=0.01)) == pytest.approx(0.09)
    assert us.min_hold_s(Impairment(delay_s=0.1, jitter_s=0.01, distribution="normal")) == \
        pytest.approx(0.06)
    assert us.min_hold_s(Impairment(delay_s=0.1, reorder=0.1)) == 0.0


losses = st.one_of(
    st.none(),
    st.builds(RandomLoss, st.floats(0, 1)),
    st.builds(MarkovLoss, st.floats(0, 1), st.floats(0, 1), st.floats(0, 1), st.floats(0, 1),
              st.floats(0, 1)),
    st.builds(GilbertElliottLoss, st.floats(0, 1), st.floats(0, 1), st.floats(0, 1),
              st.floats(0, 1)),
)


@given(delay=st.floats(0, 10), jitter=st.floats(0, 1), loss=losses,
       rate=st.none() | st.floats(1, 1e11), limit=st.none() | st.integers(1, 10**7),
       dist=st.sampled_from(["uniform", "normal", "pareto", "paretonormal"]))
def test_impairment_json_round_trip_is_exact(delay, jitter, loss, rate, limit, dist):
    imp = Impairment(delay_s=delay, jitter_s=jitter, distribution=dist, loss=loss,
                     rate_bit_s=rate, limit_packets=limit, corrupt=0.25)
    import json

    assert us.impairment_from_json(json.loads(json.dumps(us.impairment_to_json(imp)))) == imp


def test_impairment_json_names_bad_keys():
    with pytest.raises(ValueError, match="delay"):
        us.impairment_from_json({"delay": 1})
    with pytest.raises(ValueError, match="loss.model"):
        us.impairment_from_json({"loss": {"model": "burst"}})


class _FakeNl:
    """Stands in for the kernel side of NfqueueSocket: records what the consumer sends."""

    def __init__(self, early: list[bytes]) -> None:
        self.early: list[bytes] = []
        self._pending = early
        self.sent: list[bytes] = []
        self.maxlen: dict[int, int] = {}
        self.sock = self

    def send(self, data) -> None:
        self.sent.append(bytes(data))

    def set_maxlen(self, queue: int, maxlen: int) -> None:
        # The kernel hands packets over while we wait for its ACK.
        self.maxlen[queue] = maxlen
        self.early.extend(self._pending)
        self._pending = []


def _consumer(tmp_path, monkeypatch, forward: Impairment, backward: Impairment) -> us.Consumer:
    import json

    from nmpc_testbed import channel

    # The consumer points Channel's table lookup at its own tables (it is a process of
    # its own); here the test's process gets the original back afterwards.
    monkeypatch.setattr(channel, "distribution_table", channel.distribution_table)
    config = us.UserspaceEngine()._config(PORTS, forward, backward, seed=3)
    (tmp_path / us.CONFIG_FILE).write_text(json.dumps(config))
    return us.Consumer("nt-sw", tmp_path)


def test_a_packet_read_during_a_live_change_gets_its_fate_under_the_old_settings(tmp_path,
                                                                                monkeypatch):
    import sys

    sys.path.insert(0, str(Path(__file__).parent))
    from test_nfqueue import kernel_packet

    c = _consumer(tmp_path, monkeypatch, Impairment(delay_s=0.2), Impairment(delay_s=0.2))
    c.nl = _FakeNl([kernel_packet(1, 42, b"\x45" + b"\0" * 27, ts=None)])
    new = us.UserspaceEngine()._config(PORTS, Impairment(delay_s=0.02, limit_packets=50),
                                       Impairment(delay_s=0.2), seed=3)
    c.reconfigure(new["directions"])
    assert c.nl.maxlen == {1: us.kernel_queue_maxlen(50)}
    forward = c.directions[1]
    assert forward.channel.counters()["offered"] == 1 and forward.held == 1
    (release_ns, _, queue, packet_id, _) = c.heap[0]
    assert (queue, packet_id) == (1, 42)
    assert forward.channel.impairment.delay_s == 0.02 and forward.channel.limit == 50
    # Held for the 200 ms it came under, not the 20 ms that followed.
    assert release_ns - forward.last_arrival_ns == pytest.approx(0.2e9, abs=1e3)


def test_loss_and_release_order_follow_the_channel(tmp_path, monkeypatch):
    import sys

    sys.path.insert(0, str(Path(__file__).parent))
    from test_nfqueue import kernel_packet

    from nmpc_testbed.channel import Channel

    forward = Impairment(delay_s=0.01, loss=RandomLoss(0.3), jitter_s=0.005,
                         distribution="pareto")
    c = _consumer(tmp_path, monkeypatch, forward, Impairment())
    c.nl = _FakeNl([])
    c.real_minus_mono_ns = 0
    twin = Channel(forward, seed=us.direction_seed(3, "forward"),
                   default_limit=us.limit_packets(forward))
    expected = {}
    for i in range(200):
        t_ns = 1_000_000_000 + i * 1_000_000
        data = bytearray(kernel_packet(1, i, b"\x45" + b"\0" * 27,
                                       ts=(t_ns // 10**9, t_ns % 10**9 // 1000)))
        c._handle(data, len(data), t_ns + 1)
        got = twin.offer(t_ns / 1e9, 28 + us.ETH_HLEN)
        if got:
            expected[i] = int(got[0].release_s * 1e9)
    c._flush()
    held = {packet_id: release for release, _, _, packet_id, _ in c.heap}
    assert held == expected  # the same fates and release times as a sim Channel
    drops = [m for data in c.nl.sent for m in nq.split_messages(data)]
    assert len(drops) == 200 - len(expected)
    c._release(10**12)
    c._flush()
    accepts = c.nl.sent[-1]
    ids = [struct.unpack_from(">II", accepts, m.offset + 24) for m in nq.split_messages(accepts)]
    assert [pid for _, pid in ids] == sorted(expected, key=lambda i: (expected[i], i))
    assert all(code == nq.NF_ACCEPT for code, _ in ids)


def test_jitter_tables_come_from_the_engine_and_a_missing_one_changes_nothing(tmp_path,
                                                                           monkeypatch):
    from nmpc_testbed import channel

    forward = Impairment(delay_s=0.05, jitter_s=0.01, distribution="normal")
    c = _consumer(tmp_path, monkeypatch, forward, Impairment())
    assert c.directions[1].channel._table == channel.distribution_table("normal")
    assert channel.distribution_table is not c._table or "normal" in c.tables
    c.nl = _FakeNl([])
    change = us.UserspaceEngine()._config(
        PORTS, Impairment(delay_s=0.05, jitter_s=0.01, distribution="pareto"), Impairment(),
        seed=3)
    with pytest.raises(LabError, match="pareto"):
        c.reconfigure(change["directions"])  # no tables sent
    assert c.directions[1].channel.impairment == forward
    c.reconfigure(change["directions"], change["tables"])
    assert c.directions[1].channel.impairment.distribution == "pareto"
