"""The userspace impairment engine: NFQUEUE rules, a consumer process, a control socket.

For kernels without ``sch_netem``. Inside the testbed's switch namespace (never the
host's), iptables-nft (and ip6tables-nft) rules on the FORWARD chain queue every
bridged IP packet by the bridge port it is about to leave by: out by the port toward
the plant = the forward channel (queue 1), out by the port toward the controller = the
backward channel (queue 2). That is the egress of a port, where netem would sit (with
``path = "ingress"``, the port it came in by instead).

A consumer process in that namespace holds each packet and answers the kernel: DROP
when ``Channel`` says lost (or over ``limit``), ACCEPT at the release time ``Channel``
gives, verdicts out of order by packet id. The packet's fate comes only from
``nmpc_testbed.network.channel.Channel``, the model the ``sim`` mode uses too, so the lab and
the model decide alike. Live changes go over a unix socket to the running consumer
(``Channel.reconfigure``: queued packets keep their release times, like ``tc qdisc
change``).

The consumer's reading, holding and releasing (``nfqueue_io``) run in C where the
package's build made ``_nfqueue_io`` (setup.py; gcc, Python's and Linux's headers),
else in Python: same verdicts, more CPU per packet. ``health`` says which (``io``,
``io_detail``) and why; ``UserspaceEngine(io="python")`` asks for the fallback.

Fail closed: the rules have no ``--queue-bypass``, and fail-open is off, so with no
consumer (dead, killed, never started) the kernel drops the queued traffic instead of
passing it unimpaired; ``health`` says so.

What the engine does about netem's settings, and where it differs:
- Arrival time is the kernel's receive timestamp of the packet (NFQA_TIMESTAMP; the
  consumer enables kernel RX timestamps with one SO_TIMESTAMPNS socket), so the time a
  packet waits before the consumer reads it is part of its delay, not added to it.
- Packet size for ``rate`` is the L2 length, IP length + 14 (Ethernet header), which is
  what netem counts on a bridge port.
- ``corrupt``: netem flips one random bit of the frame and fixes no checksum, so the
  receiver's IP/UDP/TCP checksum throws the packet away (as a ``UdpInCsumErrors`` etc.).
  Here one random bit of the IP packet is flipped, no checksum fixed: the same outcome.
  The Ethernet header is out of reach at the IP hook, so its 14 bytes are never the
  ones hit (netem's draw covers them too).
- ``duplicate``: NFQUEUE gives one verdict per packet, so the second copy is sent by the
  consumer itself at its own release time, as an Ethernet frame on the packet's output
  port (NFQA_IFINDEX_PHYSOUTDEV, AF_PACKET): source MAC from the packet (NFQA_HWADDR),
  destination from a multicast or broadcast IP address, else the one MAC the bridge
  learned behind that port (its FDB).
  Where a port has no or several learned MACs (a physical port with a switch behind
  it) a unicast copy cannot be addressed: it is not sent, and counted as
  ``duplicates_unsent``.
- ``path = "ingress"`` (the paper's incoming path, IFB for netem): the direction's rule
  matches the port its packets enter by (the sender's) instead of the one they leave by.
- GSO: the kernel segments GSO packets before queueing them (no NFQA_CFG_F_GSO), so each
  wire-size packet gets its own fate.
- Non-IP frames (ARP) are not queued and pass unimpaired.
- ``limit_packets`` unset (callers normally resolve it first, ``network.limits.resolve_limits``):
  ``network.limits.auto_limit_packets``, the formula both engines use. The kernel's queue
  length is set ``KERNEL_QUEUE_MARGIN`` above the limit, so only ``Channel`` decides
  drops, never the kernel.

Seeds: ``apply(..., seed=)``, else a random seed; either way it is recorded in the state
folder and shown by ``health``. The forward channel uses ``direction_seed(seed,
"forward")``, the backward one ``direction_seed(seed, "backward")``; the bit a corrupt
packet gets flipped comes from a third stream, so each channel draws exactly what a
``Channel`` seeded the same way draws in the sim mode, given the same packets.

Runs (``begin_run``, docs/networks.md): a run hands the consumer its ``RunClock`` (seed,
time zero, state period). From then on each packet of the loop (its UDP payload starts
with the wire header) draws its fate from the stream keyed by its place in the loop
(``nmpc_testbed.network.pairing``), exactly as the run's sim twin draws it, whatever
else the channel carries; ``fates`` returns each such packet's fate. A trace's zero is
the run's time zero; outside a run it is when the trace was applied (re-applying the
same trace keeps it). A measured delay reaches the consumer as its file's path (the
impairment codec), and the consumer reads the file.
"""

from __future__ import annotations

import contextlib
import ctypes
import gc
import json
import os
import random
import secrets
import shutil
import signal
import socket
import struct
import subprocess
import sys
import time
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

from nmpc_testbed import wire
from nmpc_testbed.config.delays import DelayTrace
from nmpc_testbed.config.profiles import (
    DIRECTIONS,
    Impairment,
    impairment_from_table,
    impairment_to_table,
)
from nmpc_testbed.core import procfs
from nmpc_testbed.core.errors import LabError, NeedsRootError, ProfileError
from nmpc_testbed.core.ethernet import udp_payload
from nmpc_testbed.core.files import atomic_write_text, temporary_files
from nmpc_testbed.core.linux import CLONE_NEWNET, SO_TIMESTAMPNS
from nmpc_testbed.core.realtime import fifo, low_timer_slack
from nmpc_testbed.network import channel as channel_module
from nmpc_testbed.network.channel import FATE_COLUMNS, Channel, distribution_table
from nmpc_testbed.network.limits import JITTER_SPREAD, auto_limit_packets
from nmpc_testbed.network.pairing import RunClock
from nmpc_testbed.testbed.engines import Ports
from nmpc_testbed.testbed.engines import nfqueue as nq
from nmpc_testbed.testbed.engines.nfqueue_io import lateness_quantile_us, make_io
from nmpc_testbed.testbed.netns import netns_path

QUEUES = {"forward": 1, "backward": 2}
CHAIN = "NMPC-USERSPACE"
IPTABLES = ("iptables-nft", "ip6tables-nft")
# The kernel holds this many more packets than Channel's limit, so the kernel queue never
# drops before Channel does (the consumer may be a little behind in reading).
KERNEL_QUEUE_MARGIN = 8192
# A verdict reaches the receiver about this much later (reinjection, bridge, veth),
# measured here; releasing that early centres the delay error on zero. (How late the
# consumer wakes is measured and met by nfqueue_io itself: its wake-up advance.)
RELEASE_LEAD_US = 20.0
# One wake-up releases what is due within +-half of this, and the next wake-up comes no
# sooner: it bounds wake-ups (and CPU) at high packet rates.
RELEASE_QUANTUM_US = 200.0
# A verdict due within this of a wake-up is sent when due by spinning (nfqueue_io's
# spin_ns): a sleep in this VM wakes 5-80 us late, which a measured delay distribution
# only a few hundred us wide would show. 0: sleep only.
RELEASE_SPIN_US = 150.0
# The consumer's I/O: "auto" is the C fast path when built (setup.py), else the
# Python one; "python" forces the fallback, "c" refuses to start without the fast path.
IO_PATHS = ("auto", "c", "python")
# SCHED_FIFO priority of the consumer: its wake-ups then preempt ordinary processes,
# which is what keeps the p99 error small on a busy machine. Its CPU use is bounded by
# the packet rate and the kernel's RT throttling; None keeps normal scheduling.
REALTIME_PRIORITY: int | None = 10
# A release this much after its time counts as late in health (the delay goal's bound).
LATE_NS = 500_000

PID_FILE = "userspace.pid"
SOCKET_FILE = "userspace.sock"
CONFIG_FILE = "userspace.json"
STATS_FILE = "userspace-stats.json"
LOG_FILE = "userspace.log"

_CONSUMER_MODULE = "nmpc_testbed.testbed.engines.userspace"


# --------------------------------------------------------------------------- values


def direction_seed(seed: int, direction: str) -> int:
    """The seed of one direction's Channel, derived from the testbed's seed."""
    return seed * 2 + DIRECTIONS.index(direction)


def limit_packets(imp: Impairment) -> int:
    """Channel's limit: the profile's, else the one formula both engines use."""
    return imp.limit_packets or auto_limit_packets(imp)


def min_hold_s(imp: Impairment) -> float:
    """The shortest time a packet can stay in the channel (0 when reordering sends at once)."""
    if imp.reorder > 0:
        return 0.0
    if imp.delay_source is not None:
        return imp.delay_source.min_delay_s
    return max(0.0, imp.delay_s - JITTER_SPREAD.get(imp.distribution, 4.0) * imp.jitter_s)


def delay_tables(*impairments: Impairment) -> dict[str, list[int]]:
    """The jitter tables these impairments draw from, computed here (numpy, scipy) so the
    consumer never imports those in its loop: a live change to a normal jitter would
    otherwise stall every held packet for the import."""
    names = {imp.distribution for imp in impairments
             if imp.distribution != "uniform" and imp.jitter_s > 0}
    return {name: list(distribution_table(name)) for name in sorted(names)}


def kernel_queue_maxlen(limit_packets: int) -> int:
    return limit_packets + KERNEL_QUEUE_MARGIN


# --------------------------------------------------------------------------- rules


def _in_netns(netns: str, argv: list[str], input_text: str | None = None,
              check: bool = True) -> subprocess.CompletedProcess[str]:
    """Run a command in the switch namespace only (nsenter --net), never on the host."""
    path = netns_path(netns)
    if not path.exists():
        raise LabError(f"network namespace {netns!r} does not exist ({path})")
    try:
        done = subprocess.run(["nsenter", f"--net={path}", "--", *argv], input=input_text,
                              capture_output=True, text=True, timeout=20)
    except FileNotFoundError:
        raise LabError("nsenter is missing (util-linux)") from None
    if check and done.returncode != 0:
        raise LabError(f"in namespace {netns!r}: `{' '.join(argv)}` failed: "
                       f"{(done.stderr or done.stdout).strip()}")
    return done


EGRESS = {"forward": "egress", "backward": "egress"}


def rule_specs(ports: Ports, paths: Mapping[str, str] = EGRESS) -> list[str]:
    """The rules of the engine's chain, in iptables syntax (the same for IPv4 and IPv6).

    ``egress`` (netem's place): match the port a packet leaves by, so every packet
    toward the plant is the forward channel whichever port it came in by. ``ingress``
    (the paper's incoming path): match the port it entered by, the sender's, so every
    packet from the controller is the forward channel wherever it goes. A packet cannot
    enter and leave by one port, so no packet matches two rules. No --queue-bypass:
    fail closed.
    """
    out = []
    for direction in DIRECTIONS:
        if paths[direction] == "ingress":
            match = f"--physdev-in {ports.ingress_port(direction)}"
        else:
            match = f"--physdev-out {ports.egress_port(direction)}"
        out.append(f"-A {CHAIN} -m physdev {match} --physdev-is-bridged "
                   f"-j NFQUEUE --queue-num {QUEUES[direction]}")
    return out


def _restore_script(ports: Ports, paths: Mapping[str, str] = EGRESS) -> str:
    # Declaring the chain in --noflush mode empties it, so re-applying replaces the rules
    # in one transaction: a change of path never leaves a packet unqueued.
    return "\n".join(["*filter", f":{CHAIN} - [0:0]", *rule_specs(ports, paths), "COMMIT", ""])


def install_rules(ports: Ports, paths: Mapping[str, str] = EGRESS) -> None:
    for tool in IPTABLES:
        _in_netns(ports.switch_netns, [f"{tool}-restore", "--noflush"],
                  input_text=_restore_script(ports, paths))
        jump = _in_netns(ports.switch_netns, [tool, "-w", "-C", "FORWARD", "-j", CHAIN],
                         check=False)
        if jump.returncode != 0:
            _in_netns(ports.switch_netns, [tool, "-w", "-I", "FORWARD", "1", "-j", CHAIN])


def rules_present(ports: Ports, paths: Mapping[str, str] = EGRESS) -> bool:
    """Are the jump and both queue rules there, for IPv4 and IPv6?"""
    if not netns_path(ports.switch_netns).exists():
        return False
    for tool in IPTABLES:
        done = _in_netns(ports.switch_netns, [tool, "-w", "-S"], check=False)
        lines = set(done.stdout.splitlines())
        if done.returncode != 0 or f"-A FORWARD -j {CHAIN}" not in lines:
            return False
        if not set(rule_specs(ports, paths)) <= lines:
            return False
    return True


def remove_rules(ports: Ports) -> None:
    """Delete the jump and the chain; missing pieces (or namespace) are already gone."""
    if not netns_path(ports.switch_netns).exists():
        return
    for tool in IPTABLES:
        while _in_netns(ports.switch_netns, [tool, "-w", "-D", "FORWARD", "-j", CHAIN],
                        check=False).returncode == 0:
            pass
        _in_netns(ports.switch_netns, [tool, "-w", "-F", CHAIN], check=False)
        _in_netns(ports.switch_netns, [tool, "-w", "-X", CHAIN], check=False)


# --------------------------------------------------------------------------- control


def _control(state_dir: Path, request: dict[str, Any], timeout_s: float = 2.0) -> dict[str, Any]:
    """One request to the consumer over its unix socket; LabError if it does not answer."""
    path = state_dir / SOCKET_FILE
    try:
        with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
            s.settimeout(timeout_s)
            s.connect(str(path))
            s.sendall(json.dumps(request).encode() + b"\n")
            data = b""
            while not data.endswith(b"\n"):
                chunk = s.recv(1 << 16)
                if not chunk:
                    break
                data += chunk
    except (OSError, TimeoutError) as e:
        raise LabError(f"the userspace consumer does not answer on {path}: {e}") from None
    try:
        reply = json.loads(data)
    except ValueError:
        raise LabError(f"the userspace consumer sent a bad reply on {path}: {data[:80]!r}") from None
    if not reply.get("ok"):
        raise LabError(f"the userspace consumer refused {request.get('op')!r}: "
                       f"{reply.get('error', 'no reason given')}")
    return reply


def _read_pid(state_dir: Path) -> int | None:
    try:
        return int((state_dir / PID_FILE).read_text().strip())
    except (OSError, ValueError):
        return None


def _is_our_consumer(pid: int, state_dir: Path) -> bool:
    """Is ``pid`` alive and the consumer of this state folder (not a recycled pid)?"""
    argv = procfs.cmdline(pid)
    return (procfs.is_running(pid) and _CONSUMER_MODULE in argv
            and str(state_dir) in argv)


# --------------------------------------------------------------------------- engine


class UserspaceEngine:
    """Per-direction impairment by an NFQUEUE consumer; see the module docstring.

    Holds no per-testbed state: the consumer's pid, socket and configuration live in
    ``ports.state_dir``, so another process (``status``, ``down``) picks up from there.
    The seed (``apply(..., seed=)``, else random) is fixed when the consumer starts.
    """

    name: ClassVar[str] = "userspace"

    def __init__(self, start_timeout_s: float = 10.0, release_lead_us: float = RELEASE_LEAD_US,
                 release_quantum_us: float = RELEASE_QUANTUM_US,
                 realtime_priority: int | None = REALTIME_PRIORITY, io: str = "auto",
                 release_spin_us: float = RELEASE_SPIN_US) -> None:
        if io not in IO_PATHS:
            raise ValueError(f"io = {io!r} (allowed: {', '.join(IO_PATHS)})")
        self.start_timeout_s = start_timeout_s
        self.release_lead_us = release_lead_us
        self.release_quantum_us = release_quantum_us
        self.release_spin_us = release_spin_us
        self.realtime_priority = realtime_priority
        self.io = io

    # -- what the host can do --------------------------------------------------------

    @classmethod
    def available(cls) -> tuple[bool, str]:
        if os.geteuid() != 0:
            return False, "needs root (NFQUEUE and namespaces); run as root"
        missing = [t for t in (*IPTABLES, *(f"{t}-restore" for t in IPTABLES), "nsenter")
                   if shutil.which(t) is None]
        if missing:
            return False, f"missing {', '.join(missing)} (apt-get install iptables util-linux)"
        if not Path("/proc/sys/net/bridge").exists():
            return False, "br_netfilter is not loaded (modprobe br_netfilter)"
        try:
            nq.NfqueueSocket(rcvbuf_bytes=1 << 16).close()
        except Exception as e:  # noqa: BLE001 - any failure means: not usable here
            return False, f"no NFQUEUE netlink: {e}"
        return True, "iptables-nft NFQUEUE + physdev in the switch namespace, userspace consumer"

    def check(self, forward: Impairment, backward: Impairment, source: str,
              *, seed: int | None = None) -> None:
        """ProfileError naming the field of a setting this engine cannot honour exactly."""
        # Everything netem has is honoured (see the module docstring for how); what is
        # left to refuse is what no engine could do, which the profile parser refuses.
        for direction, imp in (("forward", forward), ("backward", backward)):
            if imp.path not in ("egress", "ingress"):
                raise ProfileError(source, f"{direction}.path",
                                   f"= {imp.path!r} (allowed: egress, ingress)")

    # -- what it would do, and doing it ----------------------------------------------

    def _config(self, ports: Ports, forward: Impairment, backward: Impairment,
                seed: int) -> dict[str, Any]:
        directions = {}
        for direction, imp in (("forward", forward), ("backward", backward)):
            limit = limit_packets(imp)
            directions[direction] = {
                "queue": QUEUES[direction],
                "port": ports.egress_port(direction),
                "impairment": impairment_to_table(imp, full=True),
                "limit_packets": limit,
                "kernel_queue_maxlen": kernel_queue_maxlen(limit),
                "seed": direction_seed(seed, direction),
            }
        return {"testbed": ports.testbed, "switch_netns": ports.switch_netns,
                "bridge": ports.bridge, "seed": seed, "directions": directions,
                "tables": delay_tables(forward, backward),
                "paths": {"forward": forward.path, "backward": backward.path},
                "release_lead_us": self.release_lead_us,
                "release_quantum_us": self.release_quantum_us,
                "release_spin_us": self.release_spin_us,
                "realtime_priority": self.realtime_priority, "io": self.io}

    def plan(self, ports: Ports, forward: Impairment, backward: Impairment,
             *, seed: int | None = None) -> list[str]:
        self.check(forward, backward, "<plan>")
        seed_text = "random, recorded at apply" if seed is None else None
        lines = [f"netns {ports.switch_netns}: {tool} -I FORWARD 1 -j {CHAIN}"
                 for tool in IPTABLES]
        paths = {"forward": forward.path, "backward": backward.path}
        lines += [f"netns {ports.switch_netns}: {tool} {spec}" for tool in IPTABLES
                  for spec in rule_specs(ports, paths)]
        lines.append(f"netns {ports.switch_netns}: consumer `{sys.executable} -m "
                     f"{_CONSUMER_MODULE} --netns {ports.switch_netns} --state-dir "
                     f"{ports.state_dir}` (pid in {ports.state_dir / PID_FILE}, control "
                     f"socket {ports.state_dir / SOCKET_FILE})")
        for direction, imp in (("forward", forward), ("backward", backward)):
            limit = limit_packets(imp)
            lines.append(
                f"{direction}: queue {QUEUES[direction]}, copy packet, kernel maxlen "
                f"{kernel_queue_maxlen(limit)}, channel limit {limit}, seed "
                f"{seed_text or direction_seed(seed, direction)}, "
                f"{json.dumps(impairment_to_table(imp, full=True), sort_keys=True)}")
        return lines

    def apply(self, ports: Ports, forward: Impairment, backward: Impairment,
              *, seed: int | None = None) -> None:
        """Start the consumer and the rules the first time; later, change it in place.

        A consumer that died is started afresh (its held packets were dropped anyway).
        """
        self.check(forward, backward, "<apply>")
        state_dir = Path(ports.state_dir)
        pid = _read_pid(state_dir)
        if pid is not None and _is_our_consumer(pid, state_dir):
            old = json.loads((state_dir / CONFIG_FILE).read_text())
            if seed is not None and seed != old["seed"]:
                raise LabError(f"the running userspace consumer has seed {old['seed']}; a "
                               f"live change cannot reseed it to {seed} (down and up again)")
            config = self._config(ports, forward, backward, old["seed"])
            _control(state_dir, {"op": "reconfigure", "directions": config["directions"],
                                 "tables": config["tables"]})
            atomic_write_text(state_dir / CONFIG_FILE, json.dumps(config, indent=1), fsync=False)
        else:
            if seed is None:
                seed = secrets.randbits(32)
            config = self._config(ports, forward, backward, seed)
            self._start_consumer(ports, config)
        install_rules(ports, config["paths"])

    def _start_consumer(self, ports: Ports, config: dict[str, Any]) -> None:
        state_dir = Path(ports.state_dir)
        state_dir.mkdir(parents=True, exist_ok=True)
        for name in (SOCKET_FILE, STATS_FILE):
            with contextlib.suppress(FileNotFoundError):
                (state_dir / name).unlink()
        atomic_write_text(state_dir / CONFIG_FILE, json.dumps(config, indent=1), fsync=False)
        if not netns_path(ports.switch_netns).exists():
            raise LabError(f"network namespace {ports.switch_netns!r} does not exist")
        argv = [sys.executable, "-m", _CONSUMER_MODULE, "--netns", ports.switch_netns,
                "--state-dir", str(state_dir)]
        with (state_dir / LOG_FILE).open("ab") as log:
            proc = subprocess.Popen(argv, stdin=subprocess.DEVNULL, stdout=log, stderr=log,
                                    start_new_session=True, close_fds=True)
        # Recorded before anything relies on it, so remove() finds it even if we die now.
        atomic_write_text(state_dir / PID_FILE, f"{proc.pid}\n", fsync=False)
        deadline = time.monotonic() + self.start_timeout_s
        while True:
            code = proc.poll()
            if code is not None:
                raise LabError(f"the userspace consumer exited with status {code} at start: "
                               f"{self._log_tail(state_dir)}")
            try:
                _control(state_dir, {"op": "ping"}, timeout_s=0.5)
                return
            except LabError:
                if time.monotonic() > deadline:
                    proc.kill()
                    proc.wait()
                    raise LabError(f"the userspace consumer did not answer within "
                                   f"{self.start_timeout_s:g} s: {self._log_tail(state_dir)}"
                                   ) from None
                time.sleep(0.02)

    @staticmethod
    def _log_tail(state_dir: Path) -> str:
        try:
            lines = (state_dir / LOG_FILE).read_text(errors="replace").strip().splitlines()
        except OSError:
            return "(no log)"
        return " | ".join(lines[-3:]) or "(empty log)"

    # -- runs ---------------------------------------------------------------------------

    def begin_run(self, ports: Ports, clock: RunClock) -> dict[str, Any]:
        """A run starts: its loop's packets draw from streams keyed by ``clock`` (paired
        with its sim twin), their fates are recorded, traces count from its time zero."""
        reply = _control(Path(ports.state_dir), {"op": "run", "clock": clock.as_dict()})
        return {"paired": True, "seed": clock.seed, "trace_t0_ns": reply.get("trace_t0_ns")}

    def fates(self, ports: Ports) -> dict[str, Any]:
        """The fate of each loop packet since the run began: ``columns``
        (``channel.FATE_COLUMNS``) and the rows per direction, times in seconds from the
        run's time zero."""
        return _control(Path(ports.state_dir), {"op": "fates"}, timeout_s=10.0)

    # -- reading it back ----------------------------------------------------------------

    def read_back(self, ports: Ports) -> dict[str, Impairment]:
        """The impairments the running consumer's channels hold now."""
        reply = _control(Path(ports.state_dir), {"op": "status"})
        return {d: impairment_from_table(reply["directions"][d]["impairment"],
                                      "the userspace consumer's status", d)
                for d in DIRECTIONS}

    def counters(self, ports: Ports) -> dict[str, dict[str, int]]:
        """Per direction: offered, sent, dropped (= dropped_loss + dropped_limit +
        overruns), duplicated, corrupted, reordered, held, duplicates_unsent. From the
        consumer, or its last snapshot when it no longer answers."""
        state_dir = Path(ports.state_dir)
        try:
            reply = _control(state_dir, {"op": "status"}, timeout_s=1.0)
        except LabError:
            try:
                reply = json.loads((state_dir / STATS_FILE).read_text())
            except (OSError, ValueError):
                return {d: {} for d in DIRECTIONS}
        return {d: reply["directions"][d]["counters"] for d in DIRECTIONS}

    def health(self, ports: Ports) -> dict[str, object]:
        state_dir = Path(ports.state_dir)
        pid = _read_pid(state_dir)
        alive = pid is not None and _is_our_consumer(pid, state_dir)
        out: dict[str, object] = {"engine": self.name, "pid": pid, "alive": alive}
        problems = []
        status: dict[str, Any] | None = None
        if not alive:
            problems.append("consumer not running: traffic is dropped (fail closed)"
                            + (f"; last log: {self._log_tail(state_dir)}" if pid else ""))
        else:
            try:
                status = _control(state_dir, {"op": "status"}, timeout_s=1.0)
            except LabError as e:
                problems.append(f"consumer not answering: {e}")
        out["answering"] = status is not None
        try:
            paths = json.loads((state_dir / CONFIG_FILE).read_text())["paths"]
        except (OSError, ValueError, KeyError):
            paths = EGRESS
        rules = rules_present(ports, paths)
        out["rules"] = rules
        if not rules:
            problems.append(f"NFQUEUE rules missing in namespace {ports.switch_netns!r}")
        if status is not None:
            for key in ("seed", "io", "io_detail", "cpu_pct", "cpu_pct_total", "enobufs",
                        "verdict_errors", "parse_errors", "wakeups", "wake_advance_us",
                        "late_releases", "max_late_ms", "release_lateness_us", "uptime_s",
                        "notes", "run", "trace_t0_ns"):
                out[key] = status.get(key)
            out["backlog"] = {d: status["directions"][d]["counters"]["held"] for d in DIRECTIONS}
            out["kernel_queue"] = {d: status["directions"][d]["kernel"] for d in DIRECTIONS}
            out["overruns"] = sum(status["directions"][d]["counters"]["overruns"]
                                  for d in DIRECTIONS) + status["enobufs"]
            if status["verdict_errors"] or status["parse_errors"]:
                problems.append(f"{status['verdict_errors']} verdicts refused by the kernel "
                                f"(last errno {status['last_verdict_errno']}), "
                                f"{status['parse_errors']} messages unreadable")
            for d in DIRECTIONS:
                if not status["directions"][d]["kernel"].get("bound"):
                    problems.append(f"{d} queue {QUEUES[d]} is not bound to the consumer")
                unsent = status["directions"][d]["counters"]["duplicates_unsent"]
                if unsent:
                    problems.append(f"{d}: {unsent} duplicate copies could not be sent (no "
                                    "single MAC learned behind the port)")
        out["ok"] = not problems
        out["detail"] = "; ".join(problems) if problems else (
            f"consumer pid {pid} answering, rules in place")
        if status is not None and status.get("io") != "c":
            # Works, but costs more CPU per packet: say so where people look.
            out["detail"] += f"; {status.get('io_detail')}"
        return out

    def remove(self, ports: Ports) -> None:
        """Stop the consumer (by its recorded pid), delete the rules and the state files."""
        state_dir = Path(ports.state_dir)
        pid = _read_pid(state_dir)
        if pid is not None and _is_our_consumer(pid, state_dir):
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGTERM)
            deadline = time.monotonic() + 3.0
            while _is_our_consumer(pid, state_dir) and time.monotonic() < deadline:
                time.sleep(0.01)
            if _is_our_consumer(pid, state_dir):
                with contextlib.suppress(ProcessLookupError):
                    os.kill(pid, signal.SIGKILL)
            # Reap it when it is our child (tests); otherwise init does.
            with contextlib.suppress(ChildProcessError, OSError):
                os.waitpid(pid, os.WNOHANG)
        remove_rules(ports)
        for name in (SOCKET_FILE, PID_FILE, CONFIG_FILE, STATS_FILE, LOG_FILE):
            for path in (state_dir / name, *temporary_files(state_dir / name)):
                with contextlib.suppress(FileNotFoundError):
                    path.unlink()


# --------------------------------------------------------------------------- consumer


@dataclass(slots=True)
class _Direction:
    name: str
    queue: int
    channel: Channel
    duplicates_unsent: int = 0
    clock: RunClock | None = None  # the run in progress: loop packets are keyed by it

    def offer(self, now_s: float, size_bytes: int, head: bytes) -> list:
        """``Channel.offer`` with the packet's key when it is a packet of the run's loop."""
        clock = self.clock
        if clock is None:
            return self.channel.offer(now_s, size_bytes)
        payload = udp_payload(head)
        loop = wire.peek_header(payload) if payload is not None else None
        return self.channel.offer(now_s, size_bytes,
                                  clock.key(loop[0], loop[2]) if loop is not None else None)


class Consumer:
    """The process that holds packets: runs in the switch namespace, one loop, no threads.

    The reading, holding, releasing and sleeping are ``nfqueue_io``'s (in C when built,
    else in Python; its docstring says how it sleeps, which is what the delay error
    comes from); what is left here: the Channels (every packet's fate), duplicates and
    corruption, live changes, the control socket and housekeeping. Also:
    - timer slack cut to 1 ns, SCHED_FIFO when allowed (wake-ups then preempt ordinary
      processes); the last stretch before a verdict is spun (``RELEASE_SPIN_US``) only
      while the quantum does not batch: at 10k pps a spin per packet would cost a core;
    - the cyclic GC is off (frozen at start), collecting only young objects at
      housekeeping; the C path makes no Python objects per packet besides what
      ``Channel.offer`` makes and frees.
    """

    HOUSEKEEPING_NS = 250_000_000
    # The socket is read at least this often while lazy (see nfqueue_io), at most a
    # quarter of the shortest possible hold; below POLL_MIN_NS it is read per packet.
    POLL_MAX_NS = 2_000_000
    POLL_MIN_NS = 500_000

    def __init__(self, netns: str, state_dir: Path) -> None:
        self.netns = netns
        self.state_dir = state_dir
        config = json.loads((state_dir / CONFIG_FILE).read_text())
        self.seed = config["seed"]
        # Channel looks its jitter tables up by name; in this process they come from the
        # engine (config, reconfigure) instead of being computed with numpy and scipy.
        self.tables = {k: tuple(v) for k, v in config.get("tables", {}).items()}
        channel_module.distribution_table = self._table
        self.notes: list[str] = []
        self.directions: dict[int, _Direction] = {}
        self.limits: dict[int, int] = {}
        for name in DIRECTIONS:
            d = config["directions"][name]
            imp = impairment_from_table(d["impairment"], str(self.state_dir / CONFIG_FILE), name)
            ch = Channel(imp, seed=d["seed"], default_limit=d["limit_packets"])
            self.directions[d["queue"]] = _Direction(name, d["queue"], ch)
            self.limits[d["queue"]] = d["limit_packets"]
        self.bit_rng = random.Random(f"corrupt-bits:{self.seed}")
        # A trace's zero (CLOCK_REALTIME ns) per direction: when it was applied, or the
        # run's time zero once a run began.
        self.run_clock: RunClock | None = None
        self.trace_t0_ns: dict[str, int] = {}
        for d in self.directions.values():
            if isinstance(d.channel.impairment.delay_source, DelayTrace):
                self.trace_t0_ns[d.name] = time.time_ns()
        # For duplicates: per output port, the one MAC behind it (and when to look again
        # if none), and the AF_PACKET socket that sends the copies.
        self.peer_macs: dict[int, tuple[bytes | None, float]] = {}
        self.injectors: dict[int, socket.socket] = {}
        self.stopping = False
        self.clients: dict[int, tuple[socket.socket, bytearray]] = {}
        self.started_mono = time.monotonic()
        self.cpu_samples: list[tuple[float, float]] = []
        self.cpu_start = time.process_time()
        self.lead_ns = int(config.get("release_lead_us", 0) * 1000)
        self.quantum_ns = int(config.get("release_quantum_us", 0) * 1000)
        self.spin_ns = int(config.get("release_spin_us", 0) * 1000)
        self.realtime_priority = config.get("realtime_priority")
        self.io_wanted = config.get("io", "auto")
        self.io: Any = None
        self.io_kind = ""
        self.io_note = ""

    # -- setup ---------------------------------------------------------------------------

    def setup(self) -> None:
        libc = ctypes.CDLL(None, use_errno=True)
        with open(netns_path(self.netns)) as f:
            if libc.setns(f.fileno(), CLONE_NEWNET) != 0:
                raise LabError(f"setns into {self.netns!r}: {os.strerror(ctypes.get_errno())}")
        self.netns_ino = os.stat(netns_path(self.netns)).st_ino
        low_timer_slack()
        if self.realtime_priority:
            done, note = fifo(self.realtime_priority)
            if not done:
                self.notes.append(note)
        self._check_br_netfilter()
        # Any socket asking for RX timestamps makes the kernel stamp every packet, which
        # gives the NFQUEUE messages their arrival time.
        self.stamp_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.stamp_sock.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
        self.nl = nq.NfqueueSocket()
        self.nl.sock.setblocking(True)  # sends block; receives use MSG_DONTWAIT
        self.start_io(self.nl.fileno())
        for queue in self.directions:
            self.nl.bind(queue, kernel_queue_maxlen(self.limits[queue]))
        path = self.state_dir / SOCKET_FILE
        with contextlib.suppress(FileNotFoundError):
            path.unlink()
        self.listener = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        self.listener.bind(str(path))
        os.chmod(path, 0o600)
        self.listener.listen(8)
        self.listener.setblocking(False)
        self.socket_ino = os.stat(path).st_ino

    def start_io(self, fd: int) -> None:
        """The I/O part over the netlink socket ``fd`` (tests give a socketpair's)."""
        self.io, self.io_kind, self.io_note = make_io(
            fd, self._special, self._inject, prefer=self.io_wanted, lead_ns=self.lead_ns,
            quantum_ns=self.quantum_ns, poll_ns=self.POLL_MAX_NS, late_ns=LATE_NS)
        self.io.real_minus_mono_ns = time.time_ns() - time.monotonic_ns()
        self.io.spin_ns = self.spin_ns
        for queue, d in self.directions.items():
            self.io.add_queue(queue, d.offer, with_head=True)
        self._start_traces()
        self._update_lazy()

    def _start_traces(self) -> None:
        """Each channel's trace zero on its own clock (CLOCK_MONOTONIC seconds)."""
        for d in self.directions.values():
            t0_ns = self.trace_t0_ns.get(d.name)
            if t0_ns is not None:
                d.channel.start_trace((t0_ns - self.io.real_minus_mono_ns) / 1e9)

    def _check_br_netfilter(self) -> None:
        path = Path("/proc/sys/net/bridge/bridge-nf-call-iptables")
        if not path.exists():
            raise LabError("br_netfilter is not loaded: bridged packets never reach iptables "
                           "(modprobe br_netfilter)")
        for name in ("bridge-nf-call-iptables", "bridge-nf-call-ip6tables"):
            p = path.with_name(name)
            if p.read_text().strip() != "1":
                # Without it bridged traffic skips the FORWARD chain: unimpaired, not closed.
                p.write_text("1\n")
                self.notes.append(f"{name} was 0 in namespace {self.netns}; set to 1")

    # -- the loop ------------------------------------------------------------------------

    def run(self) -> None:
        signal.signal(signal.SIGTERM, self._on_signal)
        signal.signal(signal.SIGINT, self._on_signal)
        # A signal also writes to this pipe, which the loop watches: without it the wait
        # would resume after the handler and the loop notice only at its next timeout.
        self.wake_r, wake_w = os.pipe()
        os.set_blocking(self.wake_r, False)
        os.set_blocking(wake_w, False)
        signal.set_wakeup_fd(wake_w)
        gc.collect()
        gc.freeze()
        gc.disable()
        listen_fd = self.listener.fileno()
        self._handle_early()
        self._update_rlists()
        mono = time.monotonic_ns
        next_house = mono()
        while not self.stopping:
            if mono() >= next_house:
                self._housekeeping()
                next_house = mono() + self.HOUSEKEEPING_NS
                continue
            for fd in self.io.run(self.rlist, next_house):
                if fd == listen_fd:
                    self._accept()
                elif fd == self.wake_r:
                    with contextlib.suppress(BlockingIOError):
                        os.read(self.wake_r, 512)
                else:
                    self._client_readable(fd)
        self._shutdown()

    def _update_rlists(self) -> None:
        self.rlist = [self.wake_r, self.listener.fileno(), *self.clients]

    def _update_lazy(self) -> None:
        """Lazy reading is safe when no packet can be due sooner than four polls."""
        hold_ns = min(min_hold_s(d.channel.impairment) for d in self.directions.values()) * 1e9
        poll_ns = int(min(self.POLL_MAX_NS, hold_ns / 4))
        self.io.poll_ns = max(poll_ns, self.POLL_MIN_NS)
        self.io.lazy = poll_ns >= self.POLL_MIN_NS

    def _on_signal(self, signum, frame) -> None:
        self.stopping = True

    # -- what nfqueue_io hands back: duplicates, corruption --------------------------------

    def _special(self, queue: int, packet_id: int, deliveries, message: bytes) -> None:
        """A packet whose deliveries are not one plain copy: duplicated and/or corrupted."""
        d = self.directions[queue]
        if len(deliveries) > 1:
            # Duplicated: the kernel's verdict releases one copy, the other is sent on
            # the output port ourselves (Channel lists the extra copy first).
            self._hold_copy(d, deliveries[0], message)
        delivery = deliveries[-1]
        payload = None
        if delivery.corrupted:
            _, _, _, offset, length, _ = nq.packet_fields(message, 0, len(message))
            if length > 0:
                payload = self._flip_a_bit(message[offset:offset + length])
        self.io.hold(int(delivery.release_s * 1e9), queue, packet_id, payload)

    def _flip_a_bit(self, data) -> bytes:
        data = bytearray(data)
        bit = self.bit_rng.randrange(len(data) * 8)
        data[bit >> 3] ^= 1 << (bit & 7)
        return bytes(data)

    def _hold_copy(self, d: _Direction, delivery, message: bytes) -> None:
        """Hold the second copy of a duplicated packet as a whole Ethernet frame, for the
        port the packet leaves by (held as packet id -ifindex)."""
        p = nq.parse_packet(message, nq.NetlinkMessage(nq.MSG_TYPE_PACKET, 0, 0, 0,
                                                       len(message)))
        data = message[p.payload_offset:p.payload_offset + p.payload_len] if p.payload_len else b""
        port = p.physoutdev
        dst = (self._destination_mac(port, data)
               if port and len(data) == p.original_len else None)
        if dst is None or len(p.hwaddr) != 6:
            d.duplicates_unsent += 1
            return
        payload = self._flip_a_bit(data) if delivery.corrupted else bytes(data)
        frame = dst + p.hwaddr + struct.pack(">H", p.hw_protocol) + payload
        self.io.hold(int(delivery.release_s * 1e9), d.queue, -port, frame)

    def _destination_mac(self, ifindex: int, ip_packet) -> bytes | None:
        """The frame's destination: from a multicast/broadcast IP address, else the one
        MAC the bridge learned behind the output port (None when it knows none or many)."""
        version = ip_packet[0] >> 4 if ip_packet else 0
        if version == 4 and len(ip_packet) >= 20:
            dst = bytes(ip_packet[16:20])
            if dst == b"\xff\xff\xff\xff":
                return b"\xff" * 6
            if dst[0] >> 4 == 0xE:
                return b"\x01\x00\x5e" + bytes([dst[1] & 0x7F]) + dst[2:4]
        elif version == 6 and len(ip_packet) >= 40 and ip_packet[24] == 0xFF:
            return b"\x33\x33" + bytes(ip_packet[36:40])
        mac, look_again = self.peer_macs.get(ifindex, (None, 0.0))
        now = time.monotonic()
        if mac is None and now >= look_again:
            try:
                macs = nq.learned_macs(ifindex)
            except (OSError, LabError):
                macs = []
            mac = macs[0] if len(macs) == 1 else None
            self.peer_macs[ifindex] = (mac, now + 1.0)
        return mac

    def _inject(self, queue: int, ifindex: int, frame: bytes) -> bool:
        """Send a duplicate's copy on its port; False (and counted) when it cannot go."""
        sock = self.injectors.get(ifindex)
        try:
            if sock is None:
                sock = socket.socket(socket.AF_PACKET, socket.SOCK_RAW, 0)
                self.injectors[ifindex] = sock
                sock.bind((socket.if_indextoname(ifindex), 0))
            sock.send(frame)
        except OSError:
            self.directions[queue].duplicates_unsent += 1
            return False
        return True

    # -- housekeeping, control -----------------------------------------------------------

    def _housekeeping(self) -> None:
        self.io.real_minus_mono_ns = time.time_ns() - time.monotonic_ns()
        now = time.monotonic()
        self.cpu_samples.append((now, time.process_time()))
        while len(self.cpu_samples) > 2 and self.cpu_samples[1][0] < now - 5.0:
            self.cpu_samples.pop(0)
        gc.collect(1)
        # Do not outlive the namespace or the testbed's record of us.
        try:
            ns_ok = os.stat(netns_path(self.netns)).st_ino == self.netns_ino
        except OSError:
            ns_ok = False
        try:
            sock_ok = os.stat(self.state_dir / SOCKET_FILE).st_ino == self.socket_ino
        except OSError:
            sock_ok = False
        if not (ns_ok and sock_ok):
            print(f"consumer: {'namespace' if not ns_ok else 'control socket'} gone; exiting",
                  file=sys.stderr, flush=True)
            self.stopping = True
            return
        if not hasattr(self, "_last_snapshot") or now - self._last_snapshot >= 1.0:
            self._last_snapshot = now
            atomic_write_text(self.state_dir / STATS_FILE, json.dumps(self.status()), fsync=False)

    def _kernel_queues(self) -> dict[int, dict[str, int | bool]]:
        out: dict[int, dict[str, int | bool]] = {}
        with contextlib.suppress(OSError):
            for line in Path("/proc/net/netfilter/nfnetlink_queue").read_text().splitlines():
                f = line.split()
                if len(f) < 8:
                    continue
                out[int(f[0])] = {"bound": int(f[1]) == self.nl.portid, "total": int(f[2]),
                                  "queue_dropped": int(f[5]), "user_dropped": int(f[6])}
        return out

    def status(self) -> dict[str, Any]:
        kernel = self._kernel_queues()
        io = self.io.stats()
        directions = {}
        for d in self.directions.values():
            k = kernel.get(d.queue, {"bound": False, "total": 0, "queue_dropped": 0,
                                     "user_dropped": 0})
            overruns = int(k["queue_dropped"]) + int(k["user_dropped"])
            ch = d.channel.counters()
            q = self.io.queue_stats(d.queue)
            counters = {**ch, "sent": q["sent"], "held": q["held"],
                        "dropped": ch["dropped_loss"] + ch["dropped_limit"] + overruns,
                        "duplicates_unsent": d.duplicates_unsent, "overruns": overruns}
            directions[d.name] = {"queue": d.queue, "counters": counters, "kernel": k,
                                  "impairment": impairment_to_table(d.channel.impairment, full=True),
                                  "limit_packets": d.channel.limit}
        samples = self.cpu_samples
        now, cpu = time.monotonic(), time.process_time()
        window = (cpu - samples[0][1]) / (now - samples[0][0]) if samples and now > samples[0][0] else 0.0
        uptime = now - self.started_mono
        return {"ok": True, "pid": os.getpid(), "seed": self.seed, "directions": directions,
                "run": self.run_clock.as_dict() if self.run_clock is not None else None,
                "trace_t0_ns": dict(self.trace_t0_ns),
                "io": self.io_kind, "io_detail": self.io_note,
                "enobufs": io["enobufs"], "verdict_errors": io["verdict_errors"],
                "parse_errors": io["parse_errors"],
                "last_verdict_errno": io["last_verdict_errno"],
                "cpu_pct": round(100.0 * window, 2),
                "cpu_pct_total": (round(100.0 * (cpu - self.cpu_start) / uptime, 2)
                                  if uptime > 0 else 0.0),
                "uptime_s": round(uptime, 3), "notes": self.notes, "wakeups": io["wakeups"],
                "wake_advance_us": round(io["wake_advance_ns"] / 1e3, 1),
                "late_releases": io["late_releases"],
                "lateness_hist": io["lateness_hist"],
                "release_lateness_us": {
                    f"p{q * 100:g}": lateness_quantile_us(io["lateness_hist"], q)
                    for q in (0.5, 0.99, 0.999)},
                "max_late_ms": round((io["max_late_ns"] + LATE_NS) / 1e6, 3)
                if io["late_releases"] else 0.0}

    def _table(self, name: str) -> tuple[int, ...]:
        try:
            return self.tables[name]
        except KeyError:
            raise LabError(f"the engine sent no {name!r} jitter table") from None

    def _handle_early(self) -> None:
        """Packets that came while a config request waited for its ACK: theirs now."""
        early, self.nl.early = self.nl.early, []
        for data in early:
            self.io.handle(data, time.monotonic_ns())
        self.io.flush()

    def reconfigure(self, directions: Mapping[str, Any],
                    tables: Mapping[str, list[int]] | None = None) -> None:
        self.tables.update({k: tuple(v) for k, v in (tables or {}).items()})
        new = {name: impairment_from_table(directions[name]["impairment"], "reconfigure request",
                                           name) for name in DIRECTIONS}
        for imp in new.values():
            if imp.distribution != "uniform" and imp.jitter_s > 0:
                self._table(imp.distribution)  # refuse before anything changes
        limits = {d.queue: int(directions[d.name]["limit_packets"])
                  for d in self.directions.values()}
        for queue, limit in limits.items():
            if limit != self.limits[queue]:
                self.nl.set_maxlen(queue, kernel_queue_maxlen(limit))
                self.limits[queue] = limit
        # set_maxlen waited for the kernel's ACK; packets read meanwhile were stashed.
        # They came before the change, so they get the settings they came under.
        self._handle_early()
        for d in self.directions.values():
            before = d.channel.impairment.delay_source
            d.channel.limit = limits[d.queue]
            d.channel.reconfigure(new[d.name])
            after = new[d.name].delay_source
            if not isinstance(after, DelayTrace):
                self.trace_t0_ns.pop(d.name, None)
            elif after != before or d.name not in self.trace_t0_ns:
                # A new trace starts now, or at the run's time zero within a run.
                self.trace_t0_ns[d.name] = (self.run_clock.t0_ns if self.run_clock is not None
                                            else time.time_ns())
        self._start_traces()
        self._update_lazy()

    def begin_run(self, clock: Mapping[str, Any]) -> None:
        """A run starts: pair its loop's packets by its clock, record their fates, and
        count traces from its time zero."""
        self.run_clock = RunClock(int(clock["seed"]), int(clock["t0_ns"]),
                                  int(clock["state_period_ns"]))
        for d in self.directions.values():
            d.clock = self.run_clock
            d.channel.pair(self.run_clock.seed, d.name)
            d.channel.fates = []
            if d.name in self.trace_t0_ns:
                self.trace_t0_ns[d.name] = self.run_clock.t0_ns
        self._start_traces()

    def fates(self) -> dict[str, Any]:
        """Each loop packet's fate since the run began, its times on the run's axis
        (seconds from its time zero), as the sim twin's are."""
        if self.run_clock is None:
            return {"columns": list(FATE_COLUMNS), "forward": [], "backward": []}
        zero_s = (self.run_clock.t0_ns - self.io.real_minus_mono_ns) / 1e9
        out: dict[str, Any] = {"columns": list(FATE_COLUMNS)}
        for d in self.directions.values():
            out[d.name] = [(kind, index, offered - zero_s, copies, release - zero_s, corrupted)
                           for kind, index, offered, copies, release, corrupted
                           in d.channel.fates or ()]
        return out

    def _accept(self) -> None:
        try:
            conn, _ = self.listener.accept()
        except BlockingIOError:
            return
        conn.setblocking(False)
        self.clients[conn.fileno()] = (conn, bytearray())
        self._update_rlists()

    def _client_readable(self, fd: int) -> None:
        conn, pending = self.clients[fd]
        try:
            chunk = conn.recv(1 << 16)
        except BlockingIOError:
            return
        except OSError:
            chunk = b""
        pending += chunk
        if not chunk or b"\n" in pending or len(pending) > 1 << 20:
            del self.clients[fd]
            self._update_rlists()
            if b"\n" in pending:
                reply = self._answer(bytes(pending.split(b"\n", 1)[0]))
                with contextlib.suppress(OSError):
                    conn.setblocking(True)
                    conn.settimeout(1.0)
                    conn.sendall(json.dumps(reply).encode() + b"\n")
            conn.close()

    def _answer(self, line: bytes) -> dict[str, Any]:
        try:
            request = json.loads(line)
            op = request.get("op")
            if op == "ping":
                return {"ok": True, "pid": os.getpid()}
            if op == "status":
                return self.status()
            if op == "reconfigure":
                self.reconfigure(request["directions"], request.get("tables"))
                return self.status()
            if op == "run":
                self.begin_run(request["clock"])
                return self.status()
            if op == "fates":
                return {"ok": True, **self.fates()}
            return {"ok": False, "error": f"unknown op {op!r} (ping, status, reconfigure, run, "
                    "fates)"}
        except Exception as e:  # noqa: BLE001 - a bad request must not kill the consumer
            return {"ok": False, "error": f"{type(e).__name__}: {e}"}

    def _shutdown(self) -> None:
        with contextlib.suppress(OSError, ValueError):
            atomic_write_text(self.state_dir / STATS_FILE, json.dumps(self.status()), fsync=False)
        for conn, _ in self.clients.values():
            conn.close()
        self.listener.close()
        with contextlib.suppress(OSError):
            if os.stat(self.state_dir / SOCKET_FILE).st_ino == self.socket_ino:
                (self.state_dir / SOCKET_FILE).unlink()
        # Closing the netlink socket unbinds the queues; the kernel drops what we held.
        self.nl.close()


def consumer_main(argv: list[str]) -> int:
    import argparse

    parser = argparse.ArgumentParser(prog=f"python -m {_CONSUMER_MODULE}",
                                     description="NFQUEUE consumer of the userspace engine")
    parser.add_argument("--netns", required=True)
    parser.add_argument("--state-dir", required=True, type=Path)
    args = parser.parse_args(argv)
    if os.geteuid() != 0:
        raise NeedsRootError("the userspace consumer needs root")
    consumer = Consumer(args.netns, args.state_dir)
    try:
        consumer.setup()
    except Exception as e:
        print(f"consumer: setup failed: {e}", file=sys.stderr, flush=True)
        return 1
    print(f"consumer: pid {os.getpid()} in {args.netns}, queues "
          f"{sorted(consumer.directions)}, seed {consumer.seed}", file=sys.stderr, flush=True)
    consumer.run()
    return 0


if __name__ == "__main__":
    sys.exit(consumer_main(sys.argv[1:]))
