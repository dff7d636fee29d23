"""Bad topology/profile files and options: an error naming the file and the field, and
nothing made (no namespace, no state file)."""

from __future__ import annotations

from pathlib import Path

import pytest

from nmpc_testbed.cli import main
from tests.lab.helpers import owned_objects, snapshot_machine

GOOD_TOPOLOGY = """
[[hosts]]
name = "ctl"
role = "controller"
address = "10.77.0.1/24"

[[hosts]]
name = "plant"
role = "plant"
address = "10.77.0.2/24"
"""


def _run(capsys: pytest.CaptureFixture, *args: str) -> tuple[int, str]:
    code = main(list(args))
    out = capsys.readouterr()
    return code, out.out + out.err


TOPOLOGY_CASES = {
    # name: (file text, field the message must name, words it must contain)
    "unknown-key": (GOOD_TOPOLOGY + 'colour = "blue"\n', "hosts[1].colour", "unknown key"),
    "bad-address": (GOOD_TOPOLOGY.replace("10.77.0.2/24", "10.77.0.300/24"),
                    "hosts[1].address", "not an IPv4 address"),
    "no-plant": (GOOD_TOPOLOGY.replace('role = "plant"', 'role = "traffic"'), "hosts",
                 'role = "plant"'),
    "reserved-name": (GOOD_TOPOLOGY.replace('name = "plant"', 'name = "br"'),
                      "hosts[1].name", "reserved"),
    "missing-nic": (GOOD_TOPOLOGY.replace('address = "10.77.0.2/24"',
                                          'address = "10.77.0.2/24"\nnic = "nosuchnic0"'),
                    "hosts[1].nic", "no such network interface"),
    "not-toml": ("[[hosts]\nname = ", "", "not valid TOML"),
}


@pytest.mark.parametrize("case", sorted(TOPOLOGY_CASES))
def test_bad_topology_names_file_and_field(case: str, tmp_path: Path, testbed_name: str,
                                           any_engine: str, capsys: pytest.CaptureFixture) -> None:
    text, field, words = TOPOLOGY_CASES[case]
    path = tmp_path / f"{case}.toml"
    path.write_text(text)
    before = snapshot_machine()
    code, out = _run(capsys, "up", "--topology", str(path), "--name", testbed_name,
                     "--engine", any_engine)
    assert code == 2, out
    assert str(path) in out and words in out, out
    if field:
        assert f"{path}: {field}" in out, out
    assert snapshot_machine() == before
    assert owned_objects(testbed_name) == []


PROFILE_CASES = {
    "unknown-key": ("[forward]\ndelay = 100\n", "forward.delay", "unknown key"),
    "out-of-range": ("[backward]\nloss_pct = 120\n", "backward.loss_pct", "allowed 0..100"),
    "bad-distribution": ("[forward]\ndelay_ms = 10\njitter_ms = 1\ndistribution = \"cauchy\"\n",
                         "forward.distribution", "allowed:"),
    "reorder-without-delay": ("[forward]\nreorder_pct = 5\n", "forward.reorder_pct",
                              "needs delay_ms > 0"),
    "traffic-unknown-host": ('[[traffic]]\nname = "bg"\nkind = "udp-cbr"\nfrom = "ctl"\n'
                             'to = "robot"\nrate_pps = 100\n', "traffic[0].to",
                             "not a host of topology"),
}


@pytest.mark.parametrize("case", sorted(PROFILE_CASES))
def test_bad_profile_names_file_and_field(case: str, tmp_path: Path, testbed_name: str,
                                          any_engine: str, capsys: pytest.CaptureFixture) -> None:
    text, field, words = PROFILE_CASES[case]
    path = tmp_path / f"{case}.toml"
    path.write_text(text)
    before = snapshot_machine()
    code, out = _run(capsys, "up", "--profile", str(path), "--name", testbed_name,
                     "--engine", any_engine)
    assert code == 2, out
    assert f"{path}: {field}" in out and words in out, out
    assert snapshot_machine() == before
    assert owned_objects(testbed_name) == []


# What one engine cannot do is refused by name, before anything is made. (The userspace
# engine honours every setting a profile can hold.)
ENGINE_REFUSALS = {
    "netem": ("[forward]\ndelay_ms = 10\njitter_ms = 3000\n", "forward.jitter_ms"),
}


def test_setting_the_engine_cannot_honour(engine: str, tmp_path: Path, testbed_name: str,
                                          capsys: pytest.CaptureFixture) -> None:
    if engine not in ENGINE_REFUSALS:
        pytest.skip(f"the {engine} engine refuses no setting a profile can hold")
    text, field = ENGINE_REFUSALS[engine]
    path = tmp_path / "refused.toml"
    path.write_text(text)
    before = snapshot_machine()
    code, out = _run(capsys, "up", "--profile", str(path), "--name", testbed_name,
                     "--engine", engine)
    assert code == 2, out
    assert f"{path}: {field}" in out, out
    assert snapshot_machine() == before


@pytest.mark.parametrize("name, words", [
    ("averyverylongname", "use 1-12 characters"),
    ("abcdefghijk", "too long for topology"),
    ("Bad-Name", "lowercase letters and digits"),
])
def test_bad_testbed_name(name: str, words: str, any_engine: str,
                          capsys: pytest.CaptureFixture) -> None:
    before = snapshot_machine()
    code, out = _run(capsys, "up", "--name", name, "--engine", any_engine)
    assert code != 0 and words in out, out
    assert snapshot_machine() == before


def test_unknown_engine_and_missing_files(capsys: pytest.CaptureFixture,
                                          testbed_name: str) -> None:
    code, out = _run(capsys, "up", "--name", testbed_name, "--engine", "fastest")
    assert code != 0 and "--engine 'fastest'" in out
    code, out = _run(capsys, "up", "--name", testbed_name, "--profile", "no-such-profile")
    assert code == 2 and "no profile file by that name" in out and "paper-100-100" in out
    code, out = _run(capsys, "status", "--name", testbed_name)
    assert code != 0 and f"no testbed {testbed_name!r}" in out
    assert owned_objects(testbed_name) == []
