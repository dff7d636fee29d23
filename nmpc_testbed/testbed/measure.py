"""Measure a testbed's two channels with timestamped probes, against what was asked.

``measure(name, rate_pps, count, size)`` sends sequence-numbered UDP probes both ways at
once between the controller host and the plant host (a sender and a receiver in each
host's namespace, ``nmpc_testbed.testbed.probe``) and reports per direction:

- one-way delay: median, p1, p99, max (first copy of each probe);
- jitter: the standard deviation of the delay, and the mean |IPDV| (RFC 3393: the delay
  difference of consecutive probes, seq n and n+1, both received);
- loss with a 95 % Wilson confidence interval;
- reordering: probes arriving after one sent later (RFC 4737's "reordered");
- duplicates: extra copies of a probe;
- against the impairment in force (read back from the engine): delay error = measured -
  asked, and whether the loss is within 3 sigma (binomial) of the asked probability.

All namespaces of one host share one clock, so the one-way delays are exact (no clock
synchronisation error): the report says so. What the tool itself adds is reported
apart: the sender's pacing error (how late each probe left against its deadline; it
does not bias the delay, which is taken from the actual send time), and drops in the
probe receiver's own socket buffer (SO_RXQ_OVFL).

With ``capture=True`` a scapy capture on the two bridge ports (in the switch namespace)
also stamps each probe entering and leaving the bridge, which gives the bridge's own
transit per direction (the engine's delay without the hosts' stacks) and where a lost
probe was lost.

Asked against achieved (``achieved``): per direction the KS distance of the one-way
delays from the source (a measured distribution's CDF, a trace's delays at the send
times, netem's model of a parametric delay where it can be stated), the loss with its
95 % interval against the asked, the inversions; ``plot_report`` draws the CDFs. The
report keeps each probe (``MeasureReport.records``), and ``write_record`` writes them as
the trace CSVs a profile's ``trace =`` reads, with a profile replaying them
(``record_paths`` names the files). ``testbed.path`` measures a path to a responder with
the same pieces.

The statistics are pure functions on arrays (``probe_stats``, ``wilson_interval``,
``loss_verdict``, ``bridge_transit``), tested on hand-made sequences;
``run_probes(setup, ...)`` takes plain namespaces and addresses; ``measure`` reads
those from a named testbed.
"""

from __future__ import annotations

import contextlib
import importlib.util
import math
import os
import secrets
import select
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from nmpc_testbed.config.profiles import DIRECTIONS, GilbertElliottLoss, Impairment, MarkovLoss
from nmpc_testbed.core import procfs
from nmpc_testbed.core.errors import LabError, ProfileError
from nmpc_testbed.core.ethernet import ETHERNET_HEADER_BYTES, ETHERNET_MTU, MAX_UDP_PAYLOAD
from nmpc_testbed.testbed import probe

PROBE_PORTS = {"forward": 47_801, "backward": 47_802}
DEFAULT_RATE_PPS = 1000.0
DEFAULT_COUNT = 10_000
DEFAULT_SIZE = 64
MAX_RATE_PPS = 100_000.0
CLOCK_NOTE = ("one-way delays are exact: both hosts are namespaces of one machine and "
              "share its clock (CLOCK_REALTIME), so there is no clock synchronisation error")
Z95 = 1.959963984540054
_READY_TIMEOUT_S = 30.0  # python start-up inside a busy machine or a UML guest


# --------------------------------------------------------------------------- statistics


def wilson_interval(k: int, n: int, z: float = Z95) -> tuple[float, float]:
    """The Wilson score interval of a proportion k/n (95 % by default); (0, 1) if n = 0."""
    if n <= 0:
        return 0.0, 1.0
    p = k / n
    z2 = z * z
    denom = 1.0 + z2 / n
    centre = (p + z2 / (2 * n)) / denom
    half = z / denom * math.sqrt(p * (1 - p) / n + z2 / (4 * n * n))
    return max(0.0, centre - half), min(1.0, centre + half)


@dataclass(frozen=True, slots=True)
class DelayStats:
    """Delay of the probes of one direction, seconds."""

    count: int
    median_s: float
    p1_s: float
    p99_s: float
    max_s: float
    min_s: float
    mean_s: float
    jitter_std_s: float
    ipdv_mean_abs_s: float
    ipdv_pairs: int

    @staticmethod
    def of(delays_s: np.ndarray, ipdv_s: np.ndarray | None = None) -> DelayStats:
        if len(delays_s) == 0:
            nan = math.nan
            return DelayStats(0, nan, nan, nan, nan, nan, nan, nan, nan, 0)
        p1, med, p99 = np.percentile(delays_s, [1, 50, 99])
        ipdv = ipdv_s if ipdv_s is not None else np.empty(0)
        return DelayStats(
            count=len(delays_s), median_s=float(med), p1_s=float(p1), p99_s=float(p99),
            max_s=float(delays_s.max()), min_s=float(delays_s.min()),
            mean_s=float(delays_s.mean()), jitter_std_s=float(delays_s.std()),
            ipdv_mean_abs_s=float(np.abs(ipdv).mean()) if len(ipdv) else math.nan,
            ipdv_pairs=len(ipdv))


@dataclass(frozen=True, slots=True)
class ProbeStats:
    """What one direction's receiver saw, against what its sender sent."""

    sent: int
    received: int  # distinct probes
    lost: int
    duplicates: int  # extra copies
    reordered: int  # first copies arriving after a probe sent later
    loss: float
    loss_ci95: tuple[float, float]
    delay: DelayStats
    # Pairs (a sent before b) where b arrived first, first copies: 0 for a FIFO link.
    inversions: int = 0


def probe_stats(sent_seqs: np.ndarray, seq: np.ndarray, send_ns: np.ndarray,
                recv_ns: np.ndarray) -> ProbeStats:
    """Statistics of one direction from its records in arrival order.

    sent_seqs: the sequence numbers the sender did send (failed sends left out);
    seq, send_ns, recv_ns: one entry per datagram received, in the order received.
    Arrivals of a seq that was never sent are ignored (they cannot be a probe of ours).
    """
    sent_seqs = np.unique(np.asarray(sent_seqs, dtype=np.int64))
    seq = np.asarray(seq, dtype=np.int64)
    send_ns = np.asarray(send_ns, dtype=np.int64)
    recv_ns = np.asarray(recv_ns, dtype=np.int64)
    valid = np.isin(seq, sent_seqs)
    seq, send_ns, recv_ns = seq[valid], send_ns[valid], recv_ns[valid]
    # First copy of each seq, in arrival order.
    _, first_idx = np.unique(seq, return_index=True)
    first_idx.sort()
    duplicates = len(seq) - len(first_idx)
    first_seq = seq[first_idx]
    # Reordered: lower than the highest seq that arrived before it.
    if len(first_seq) > 1:
        running_max = np.maximum.accumulate(first_seq)
        reordered = int(np.count_nonzero(first_seq[1:] < running_max[:-1]))
    else:
        reordered = 0
    inv = count_inversions(first_seq)
    delays_s = (recv_ns[first_idx] - send_ns[first_idx]) / 1e9
    # IPDV over consecutive seqs (n, n+1), both received, in sequence order.
    order = np.argsort(first_seq, kind="stable")
    s_sorted = first_seq[order]
    d_sorted = delays_s[order]
    consecutive = np.diff(s_sorted) == 1
    ipdv = np.diff(d_sorted)[consecutive]
    sent = len(sent_seqs)
    received = len(first_seq)
    lost = sent - received
    return ProbeStats(
        sent=sent, received=received, lost=lost, duplicates=int(duplicates),
        reordered=reordered, loss=lost / sent if sent else 0.0,
        loss_ci95=wilson_interval(lost, sent), delay=DelayStats.of(delays_s, ipdv),
        inversions=inv)


def count_inversions(seq_in_arrival_order: np.ndarray) -> int:
    """Pairs that arrived in the other order than they were sent: i before j in arrival
    with seq[i] > seq[j]. (``reordered`` counts packets; this counts how far.)"""
    a = np.asarray(seq_in_arrival_order, dtype=np.int64)
    if len(a) < 2:
        return 0
    # Merge sort's count, bottom-up over runs of doubling width.
    a = a.copy()
    n, width, total = len(a), 1, 0
    while width < n:
        out = np.empty_like(a)
        for lo in range(0, n, 2 * width):
            mid, hi = min(lo + width, n), min(lo + 2 * width, n)
            left, right = a[lo:mid], a[mid:hi]
            # For each element of the right run: how many in the left run are greater.
            total += int(np.sum(len(left) - np.searchsorted(left, right, side="right")))
            out[lo:hi] = np.sort(a[lo:hi], kind="mergesort")
        a, width = out, width * 2
    return total


@dataclass(frozen=True, slots=True)
class LossVerdict:
    """Measured loss against the asked probability, by the binomial 3-sigma rule."""

    asked: float
    measured: float
    sigma: float  # binomial standard deviation of the measured fraction
    z: float  # (measured - asked) / sigma; 0 when both are exactly 0
    within_3_sigma: bool
    note: str = ""


def loss_verdict(asked: float, lost: int, sent: int, *, bursty: bool = False) -> LossVerdict:
    """Is ``lost/sent`` within 3 binomial sigma of ``asked``?

    With ``asked`` 0 or 1 the binomial sigma is 0: the verdict is then exact (no loss,
    or everything lost). For bursty models (Markov, Gilbert-Elliott) the binomial sigma
    understates the spread; the verdict says so.
    """
    measured = lost / sent if sent else math.nan
    if sent == 0:
        return LossVerdict(asked, measured, math.nan, math.nan, False, "nothing was sent")
    sigma = math.sqrt(asked * (1 - asked) / sent)
    if sigma == 0:
        ok = measured == asked
        z = 0.0 if ok else math.inf
    else:
        z = (measured - asked) / sigma
        ok = abs(z) <= 3.0
    note = ("bursty loss model: the binomial sigma understates the spread" if bursty else "")
    return LossVerdict(asked, measured, sigma, z, ok, note)


@dataclass(frozen=True, slots=True)
class Comparison:
    """One direction's measurement against the impairment in force."""

    asked_delay_s: float
    asked_jitter_s: float
    asked_loss: float
    delay_error_median_s: float
    delay_error_p1_s: float
    delay_error_p99_s: float
    delay_error_max_s: float
    loss: LossVerdict
    asked_duplicate: float = 0.0
    asked_reorder: float = 0.0


def compare(stats: ProbeStats, asked: Impairment) -> Comparison:
    d = stats.delay
    bursty = isinstance(asked.loss, MarkovLoss | GilbertElliottLoss)
    return Comparison(
        asked_delay_s=asked.delay_s, asked_jitter_s=asked.jitter_s, asked_loss=asked.loss_prob,
        delay_error_median_s=d.median_s - asked.delay_s,
        delay_error_p1_s=d.p1_s - asked.delay_s,
        delay_error_p99_s=d.p99_s - asked.delay_s,
        delay_error_max_s=d.max_s - asked.delay_s,
        loss=loss_verdict(asked.loss_prob, stats.lost, stats.sent, bursty=bursty),
        asked_duplicate=asked.duplicate, asked_reorder=asked.reorder)


@dataclass(frozen=True, slots=True)
class BridgeTransit:
    """A direction's probes as the capture on the bridge ports saw them."""

    entered: int  # distinct probes seen on the sender's port
    left: int  # distinct probes seen on the receiver's port
    lost_in_bridge: int  # entered, never left
    transit: DelayStats  # leave - enter, first copy each
    transit_error_median_s: float | None = None  # transit - asked delay
    transit_error_p99_s: float | None = None


def bridge_transit(iface: np.ndarray, direction: np.ndarray, seq: np.ndarray,
                   ts_ns: np.ndarray, direction_code: int, ingress_iface: int,
                   egress_iface: int, asked_delay_s: float | None = None) -> BridgeTransit:
    """Transit through the bridge of one direction's probes, from capture records."""
    mine = direction == direction_code
    iface, seq, ts_ns = iface[mine], seq[mine], ts_ns[mine]

    def first_seen(which: int) -> dict[int, int]:
        sel = iface == which
        s, t = seq[sel], ts_ns[sel]
        order = np.argsort(t, kind="stable")
        s, t = s[order], t[order]
        u, idx = np.unique(s, return_index=True)
        return dict(zip(u.tolist(), t[idx].tolist(), strict=True))

    entered = first_seen(ingress_iface)
    left = first_seen(egress_iface)
    both = sorted(set(entered) & set(left))
    transit = np.array([left[s] - entered[s] for s in both], dtype=np.int64) / 1e9
    ipdv = None
    if len(both) > 1:
        consecutive = np.diff(np.array(both)) == 1
        ipdv = np.diff(transit)[consecutive]
    stats = DelayStats.of(transit, ipdv)
    err_med = err_p99 = None
    if asked_delay_s is not None and stats.count:
        err_med = stats.median_s - asked_delay_s
        err_p99 = stats.p99_s - asked_delay_s
    return BridgeTransit(entered=len(entered), left=len(left),
                         lost_in_bridge=len(set(entered) - set(left)), transit=stats,
                         transit_error_median_s=err_med, transit_error_p99_s=err_p99)


# --------------------------------------------------------------------------- asked and achieved


@dataclass(frozen=True, slots=True)
class ProbeRecord:
    """One direction's probes by seq: each one's send time (0: its send failed, so it
    is no probe) and its first copy's arrival (0: lost), CLOCK_REALTIME ns."""

    send_ns: np.ndarray
    recv_ns: np.ndarray

    @property
    def sent(self) -> np.ndarray:
        return self.send_ns != 0

    @property
    def first_send_ns(self) -> int:
        """The first probe's send time (0 if none was sent)."""
        sent = self.send_ns[self.sent]
        return int(sent[0]) if len(sent) else 0

    def send_s(self, zero_ns: int) -> np.ndarray:
        """The sent probes' send times in seconds after ``zero_ns``."""
        return (self.send_ns[self.sent] - zero_ns) / 1e9

    def delay_s(self) -> np.ndarray:
        """The sent probes' one-way delays, NaN where lost."""
        send, recv = self.send_ns[self.sent], self.recv_ns[self.sent]
        out = (recv - send) / 1e9
        out[recv == 0] = math.nan
        return out


def probe_record(sent_at_ns: np.ndarray, seq: np.ndarray, recv_ns: np.ndarray) -> ProbeRecord:
    """From the sender's send times (by seq) and the receiver's rows (arrival order)."""
    send = np.asarray(sent_at_ns, dtype=np.int64)
    recv = np.zeros(len(send), dtype=np.int64)
    seq = np.asarray(seq, dtype=np.int64)
    ok = (seq >= 0) & (seq < len(send))
    seq, rns = seq[ok], np.asarray(recv_ns, dtype=np.int64)[ok]
    _, first = np.unique(seq, return_index=True)  # the first copy of each, in arrival order
    recv[seq[first]] = rns[first]
    recv[send == 0] = 0
    return ProbeRecord(send, recv)


@dataclass(frozen=True, slots=True)
class Achieved:
    """One direction's measured one-way delays and losses against what it was asked.

    ``ks_distance``: the Kolmogorov-Smirnov distance of the delays from ``source`` (a
    measured distribution's CDF; a trace's delays at the packets' send times; netem's
    model of a parametric delay), None when not computed (``ks_note`` says why).
    ``loss_within_ci``: the asked loss lies in the measured loss's 95 % interval."""

    source: str
    ks_distance: float | None
    ks_note: str
    delays: int
    loss_asked: float | None
    loss: float
    loss_ci95: tuple[float, float]
    loss_within_ci: bool | None
    inversions: int
    trace_error_p99_s: float | None = None  # a trace: |achieved - trace| per packet
    trace_error_median_s: float | None = None


def netem_model(imp: Impairment) -> tuple[Any, str]:
    """netem's model of a parametric delay as a distribution (delay + jitter x its
    table; uniform: delay +- jitter), or None and why it cannot be stated."""
    from nmpc_testbed.config.delays import DelayHistogram, DelaySamples

    if imp.jitter_s <= 0:
        return None, ("a constant delay has no distribution to compare with (the delay "
                      "error says how far from it)")
    if imp.delay_correlation > 0:
        return None, ("correlated jitter: netem's marginal distribution is then not its "
                      "table's; not computed")
    lo, hi = max(0.0, imp.delay_s - imp.jitter_s), imp.delay_s + imp.jitter_s
    what = (f"netem's model: {imp.distribution}, {imp.delay_s * 1e3:g} ms +- "
            f"{imp.jitter_s * 1e3:g} ms")
    if imp.distribution == "uniform":
        return DelayHistogram("netem model", (lo, hi), (1.0,)), what
    from nmpc_testbed.network.channel import NETEM_DIST_SCALE, distribution_table

    values = sorted(max(0.0, imp.delay_s + imp.jitter_s * t / NETEM_DIST_SCALE)
                    for t in distribution_table(imp.distribution))
    return DelaySamples("netem model", tuple(values)), what


def ks_two_sample(a: np.ndarray, b: np.ndarray) -> float:
    """The largest gap between the empirical CDFs of two samples."""
    a, b = np.sort(np.asarray(a, dtype=float)), np.sort(np.asarray(b, dtype=float))
    if len(a) == 0 or len(b) == 0:
        return math.nan
    x = np.concatenate([a, b])
    fa = np.searchsorted(a, x, side="right") / len(a)
    fb = np.searchsorted(b, x, side="right") / len(b)
    return float(np.abs(fa - fb).max())


def achieved(asked: Impairment | None, send_s: np.ndarray, delay_s: np.ndarray) -> Achieved:
    """What one direction achieved: ``send_s`` each packet's send time in seconds after
    the trace's zero (any origin without a trace), ``delay_s`` its one-way delay (NaN:
    lost). Inversions are counted in arrival order (send time + delay)."""
    send_s = np.asarray(send_s, dtype=float)
    delay_s = np.asarray(delay_s, dtype=float)
    got = ~np.isnan(delay_s)
    n, lost = len(delay_s), int(np.count_nonzero(~got))
    ci = wilson_interval(lost, n)
    arrival = np.argsort(send_s[got] + delay_s[got], kind="stable")
    inversions = count_inversions(np.flatnonzero(got)[arrival])
    src = asked.delay_source if asked is not None else None
    ks, note, what, loss_asked, err_p99, err_median = None, "", "", None, None, None
    if asked is None:
        note, what = "nothing asked to compare with", "-"
    elif src is not None and src.kind == "trace":
        pairs = [src.at(float(t)) for t in send_s]
        want = np.array([d for d, _ in pairs])
        want_lost = np.array([x for _, x in pairs], dtype=bool)
        loss_asked = float(want_lost.mean()) if src.lost is not None and n else asked.loss_prob
        keep = got & ~want_lost
        what = f"the trace's delays at the send times ({src.describe()})"
        if keep.any():
            ks = ks_two_sample(delay_s[keep], want[keep])
            err = np.abs(delay_s[keep] - want[keep])
            err_p99, err_median = float(np.percentile(err, 99)), float(np.median(err))
        else:
            note = "no packet arrived where the trace delivers"
    else:
        loss_asked = asked.loss_prob
        if src is not None:
            model, what = src, src.describe()
        else:
            model, what = netem_model(asked)
            if model is None:
                note, what = what, "-"
        if model is not None:
            if got.any():
                from nmpc_testbed.config.delays import ks_distance

                ks = ks_distance(delay_s[got], model)
            else:
                note = "nothing arrived"
        if model is not None and asked.rate_bit_s:
            note = "a rate limit queues packets, which adds to the delays drawn"
        gap_s = float(np.median(np.diff(send_s))) if n > 1 else math.inf
        spread_s = model.max_delay_s - model.min_delay_s if model is not None else 0.0
        if model is not None and asked.in_order and spread_s > gap_s:
            note = (f"in order (reorder = false) with a spread of {spread_s * 1e3:g} ms, above "
                    f"the {gap_s * 1e3:.3g} ms between packets: a packet waits for the one "
                    "ahead, so the delays are not the source's alone")
    # Wilson's bounds at k = 0 or n are 0 and 1 up to rounding.
    within = None if loss_asked is None else bool(ci[0] - 1e-12 <= loss_asked <= ci[1] + 1e-12)
    return Achieved(source=what, ks_distance=ks, ks_note=note, delays=int(got.sum()),
                    loss_asked=loss_asked, loss=lost / n if n else math.nan, loss_ci95=ci,
                    loss_within_ci=within, inversions=inversions, trace_error_p99_s=err_p99,
                    trace_error_median_s=err_median)


def format_achieved(name: str, a: Achieved) -> list[str]:
    """The asked-against-achieved lines of one direction."""
    lo, hi = a.loss_ci95
    ks = (f"KS {a.ks_distance:.4f} over {a.delays} delays" if a.ks_distance is not None
          else f"KS not computed: {a.ks_note}")
    lines = [f"  achieved      {ks}" + (f" ({a.ks_note})" if a.ks_distance is not None
                                      and a.ks_note else ""),
             f"                against {a.source}"]
    if a.trace_error_p99_s is not None:
        lines.append(f"                |achieved - trace| median {a.trace_error_median_s * 1e3:.3f}"
                     f" p99 {a.trace_error_p99_s * 1e3:.3f} ms")
    asked = "-" if a.loss_asked is None else f"{a.loss_asked * 100:.3f} %"
    verdict = ("" if a.loss_within_ci is None else
               ", asked inside the CI" if a.loss_within_ci else ", asked OUTSIDE the CI")
    lines.append(f"                loss {a.loss * 100:.3f} % (95 % CI {lo * 100:.3f} .. "
                 f"{hi * 100:.3f} %), asked {asked}{verdict}; inversions {a.inversions}")
    return lines


@dataclass(frozen=True, slots=True)
class CdfPanel:
    """One panel of ``plot_cdfs``: measured delays against a reference (a distribution
    with ``cdf``, or samples), seconds."""

    title: str
    measured_s: np.ndarray
    reference: Any = None
    reference_label: str = ""


def panels_of(achieved_by: Mapping[str, Achieved], records: Mapping[str, tuple[Impairment | None,
              np.ndarray, np.ndarray]]) -> list[CdfPanel]:
    """The CDF panels of each direction: (asked, send times, delays) per direction."""
    out = []
    for d, (asked, send_s, delay_s) in records.items():
        a = achieved_by[d]
        got = ~np.isnan(delay_s)
        src = asked.delay_source if asked is not None else None
        ref: Any = None
        if src is not None and src.kind == "trace":
            ref = src.delay_at(send_s[got])
        elif src is not None:
            ref = src
        elif asked is not None:
            ref = netem_model(asked)[0]
        ks = "" if a.ks_distance is None else f", KS {a.ks_distance:.4f}"
        out.append(CdfPanel(f"{d}{ks}", delay_s[got], ref, a.source))
    return out


def plot_cdfs(path: Path, panels: list[CdfPanel], title: str) -> Path:
    """The panels side by side, each the measured delays' CDF over its reference's."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from nmpc_testbed.core.files import atomic_write_bytes

    fig, axes = plt.subplots(1, len(panels), figsize=(5.5 * len(panels), 4.2), squeeze=False)
    for ax, p in zip(axes[0], panels, strict=True):
        x = np.sort(p.measured_s) * 1e3
        if len(x):
            ax.step(x, np.arange(1, len(x) + 1) / len(x), where="post", label="measured")
        if isinstance(p.reference, np.ndarray):
            r = np.sort(p.reference) * 1e3
            if len(r):
                ax.step(r, np.arange(1, len(r) + 1) / len(r), where="post", ls="--",
                        label="asked (trace)")
        elif p.reference is not None:
            lo = min(p.reference.min_delay_s, x[0] / 1e3 if len(x) else math.inf)
            hi = max(p.reference.max_delay_s, x[-1] / 1e3 if len(x) else -math.inf)
            grid = np.linspace(lo, hi, 800)
            ax.plot(grid * 1e3, p.reference.cdf(grid), ls="--", label="asked")
        ax.set_title(p.title, fontsize=10)
        ax.set_xlabel("one-way delay [ms]" if "RTT" not in p.title else "delay [ms]")
        ax.set_ylabel("CDF")
        ax.grid(alpha=0.3)
        ax.legend(loc="lower right", fontsize=8)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    import io

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    plt.close(fig)
    path = Path(path)
    atomic_write_bytes(path, buf.getvalue(), fsync=False)
    return path


# --------------------------------------------------------------------------- record


def record_paths(stem: Path | str) -> dict[str, Path]:
    """Where ``--record STEM`` writes: ``STEM-forward.csv``, ``STEM-backward.csv``,
    ``STEM-rtt.log`` (measure --to) and the profile ``STEM.toml`` that replays them. A
    ``.csv`` or ``.toml`` ending of STEM is dropped."""
    stem = Path(stem)
    if stem.suffix in (".csv", ".toml"):
        stem = stem.with_suffix("")
    return {"forward": stem.with_name(stem.name + "-forward.csv"),
            "backward": stem.with_name(stem.name + "-backward.csv"),
            "rtt": stem.with_name(stem.name + "-rtt.log"),
            "profile": stem.with_suffix(".toml")}


def trace_csv(send_ns: np.ndarray, delay_s: np.ndarray, lost: np.ndarray | None = None) -> str:
    """A direction's probes as the trace CSV a profile's ``trace =`` reads: ``t_s,
    delay_ms,lost``, time zero the first probe's send, a lost probe a row with lost = 1
    and the delay of the probe before it that arrived (the first arrival's, before any).
    ``delay_s`` NaN is a lost probe, unless ``lost`` says it arrived (its delay unknown:
    ``measure --to``'s probe whose echo was lost); it then gets that delay too."""
    send_ns = np.asarray(send_ns, dtype=np.int64)
    delay_s = np.asarray(delay_s, dtype=float)
    lost = np.isnan(delay_s) if lost is None else np.asarray(lost, dtype=bool)
    if len(send_ns) < 2:
        raise LabError(f"--record: {len(send_ns)} probe(s) sent: a trace needs two")
    if np.any(np.diff(send_ns) <= 0):
        i = int(np.flatnonzero(np.diff(send_ns) <= 0)[0]) + 1
        raise LabError(f"--record: probe {i} was sent no later than the one before (the wall "
                       "clock stepped back?): times must increase; measure again")
    lines = ["t_s,delay_ms,lost"]
    t0 = int(send_ns[0])
    for t, d, gone in zip(send_ns.tolist(), forward_filled(delay_s).tolist(), lost.tolist(),
                          strict=True):
        lines.append(f"{(t - t0) / 1e9:.9f},{d * 1e3:.6f},{1 if gone else 0}")
    return "\n".join(lines) + "\n"


def forward_filled(delay_s: np.ndarray) -> np.ndarray:
    """NaNs replaced by the value before them (the first value, before any; 0 if none)."""
    out = np.array(delay_s, dtype=float)
    ok = ~np.isnan(out)
    if not ok.any():
        return np.zeros_like(out)
    idx = np.where(ok, np.arange(len(out)), 0)
    np.maximum.accumulate(idx, out=idx)
    out = out[idx]
    first = int(np.flatnonzero(ok)[0])
    out[:first] = delay_s[first]
    return out


def replay_profile(description: str, traces: Mapping[str, str], *, ping: str | None = None,
                   split: float = 0.5) -> str:
    """The profile that replays a record (paths relative to it), looping: a measurement
    of one period covers the whole trace from wherever it starts."""
    lines = [f"description = {_toml_string(description)}", ""]
    for d in DIRECTIONS:
        lines.append(f"[{d}]")
        if ping is not None:
            share = split if d == "forward" else 1.0 - split
            lines += [f"trace = {_toml_string(ping)}", 'trace_format = "ping"',
                      f"trace_split = {share:g}"]
        else:
            lines.append(f"trace = {_toml_string(traces[d])}")
        lines += ["trace_loop = true", ""]
    return "\n".join(lines)


def _toml_string(text: str) -> str:
    import json

    return json.dumps(text)  # a JSON string is a TOML basic string


def write_record(report: MeasureReport, stem: Path | str) -> dict[str, Path]:
    """``measure --record``: each direction's probes as a trace CSV, and a profile
    replaying them (``record_paths``). Returns what was written."""
    from nmpc_testbed.core.files import atomic_write_text

    if report.records is None:
        raise LabError("--record: this report kept no per-probe records")
    paths = record_paths(stem)
    paths["profile"].parent.mkdir(parents=True, exist_ok=True)
    for d in DIRECTIONS:
        r = report.records[d]
        atomic_write_text(paths[d], trace_csv(r.send_ns[r.sent], r.delay_s()), fsync=False)
    when = time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime(report.started_wall_ns / 1e9))
    atomic_write_text(paths["profile"], replay_profile(
        f"replays what measure recorded on testbed {report.testbed} ({report.engine}) at "
        f"{when}: {report.count} probes each way at {report.rate_pps:g} pps",
        {d: paths[d].name for d in DIRECTIONS}), fsync=False)
    return {k: v for k, v in paths.items() if k != "rtt"}



# --------------------------------------------------------------------------- report


@dataclass(frozen=True, slots=True)
class Pacing:
    """How late the sender sent against its absolute deadlines (the tool's own error)."""

    median_s: float
    p99_s: float
    max_s: float
    mean_s: float
    achieved_pps: float


@dataclass(frozen=True, slots=True)
class DirectionReport:
    direction: str
    sender: str  # host names
    receiver: str
    stats: ProbeStats
    pacing: Pacing
    send_failures: int
    receiver_overflow: int  # datagrams the probe receiver's own socket dropped
    tos_seen: tuple[int, ...]  # distinct TOS bytes on arrival
    asked: Impairment | None
    comparison: Comparison | None
    bridge: BridgeTransit | None = None


@dataclass(frozen=True, slots=True)
class MeasureReport:
    """Everything ``measure`` found; ``as_dict`` is what ``--json`` prints."""

    testbed: str
    engine: str | None
    rate_pps: float
    count: int
    size_bytes: int
    duration_s: float
    started_wall_ns: int
    forward: DirectionReport
    backward: DirectionReport
    clock: str = CLOCK_NOTE
    engine_counters: Mapping[str, Mapping[str, int]] | None = None  # over the run, all traffic
    engine_cpu_pct: float | None = None  # the engine's process, while the probes were sent
    capture: Mapping[str, Any] | None = None
    notes: tuple[str, ...] = field(default_factory=tuple)
    # Each probe per direction (``--record``, ``--plot``, ``achieved``); not in as_dict.
    records: Mapping[str, ProbeRecord] | None = field(default=None, repr=False, compare=False)
    achieved: Mapping[str, Achieved] | None = None
    trace_t0_ns: Mapping[str, int] | None = None  # traced directions: the trace's zero

    def direction(self, name: str) -> DirectionReport:
        return self.forward if name == "forward" else self.backward

    def as_dict(self) -> dict[str, Any]:
        d = asdict(replace(self, records=None))
        d.pop("records", None)
        for name in DIRECTIONS:
            asked = self.direction(name).asked
            if asked is not None:
                from nmpc_testbed.config.profiles import impairment_to_table

                d[name]["asked"] = impairment_to_table(asked)
        return json_safe(d)


def json_safe(x: Any) -> Any:
    """NaN/inf become None, so the JSON is standard."""
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, dict):
        return {k: json_safe(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [json_safe(v) for v in x]
    return x


def format_report(r: MeasureReport) -> str:
    """The human-readable report ``measure`` prints."""

    def ms(x: float | None) -> str:
        return "-" if x is None or not math.isfinite(x) else f"{x * 1e3:.3f}"

    def pct(x: float) -> str:
        return "-" if not math.isfinite(x) else f"{x * 100:.3f} %"

    lines = [f"testbed {r.testbed}, engine {r.engine or '?'}: {r.count} probes each way at "
             f"{r.rate_pps:g} pps, {r.size_bytes} B, {r.duration_s:.2f} s",
             f"clock: {r.clock}"]
    for name in DIRECTIONS:
        d = r.direction(name)
        s = d.stats
        lines.append("")
        lines.append(f"{name} ({d.sender} -> {d.receiver})")
        lines.append(f"  delay ms      median {ms(s.delay.median_s)}  p1 {ms(s.delay.p1_s)}  "
                     f"p99 {ms(s.delay.p99_s)}  max {ms(s.delay.max_s)}")
        lines.append(f"  jitter ms     std {ms(s.delay.jitter_std_s)}  mean|IPDV| "
                     f"{ms(s.delay.ipdv_mean_abs_s)}")
        lo, hi = s.loss_ci95
        lines.append(f"  loss          {s.lost}/{s.sent} = {pct(s.loss)}  (95 % CI "
                     f"{pct(lo)} .. {pct(hi)})")
        lines.append(f"  reordered {s.reordered} (inversions {s.inversions}), duplicates "
                     f"{s.duplicates}")
        c = d.comparison
        if c is not None and d.asked is not None and d.asked.delay_source is not None:
            # A measured delay has no one asked value: the achieved lines compare it.
            kind = d.asked.delay_source.kind
            lines.append("  asked         delay and loss from a trace (see achieved)"
                         if kind == "trace" else f"  asked         delay from a {kind} (see "
                         f"achieved), loss {pct(c.asked_loss)}")
        elif c is not None:
            lines.append(f"  asked         delay {ms(c.asked_delay_s)} ms, jitter "
                         f"{ms(c.asked_jitter_s)} ms, loss {pct(c.asked_loss)}")
            lines.append(f"  delay error   median {ms(c.delay_error_median_s)}  p1 "
                         f"{ms(c.delay_error_p1_s)}  p99 {ms(c.delay_error_p99_s)}  max "
                         f"{ms(c.delay_error_max_s)} ms (measured - asked)")
            v = c.loss
            verdict = "within 3 sigma" if v.within_3_sigma else "OUTSIDE 3 sigma"
            lines.append(f"  loss verdict  {pct(v.measured)} vs {pct(v.asked)}: z = "
                         f"{v.z:+.2f}, {verdict}" + (f" ({v.note})" if v.note else ""))
        if r.achieved is not None and name in r.achieved:
            lines += format_achieved(name, r.achieved[name])
        p = d.pacing
        lines.append(f"  tool          sender late by median {ms(p.median_s)} p99 "
                     f"{ms(p.p99_s)} max {ms(p.max_s)} ms, {p.achieved_pps:.0f} pps sent; "
                     f"send failures {d.send_failures}, receiver drops {d.receiver_overflow}")
        if d.bridge is not None:
            b = d.bridge
            lines.append(f"  bridge        transit median {ms(b.transit.median_s)} p99 "
                         f"{ms(b.transit.p99_s)} max {ms(b.transit.max_s)} ms; entered "
                         f"{b.entered}, left {b.left}, lost in bridge {b.lost_in_bridge}")
            if b.transit_error_median_s is not None:
                lines.append(f"  bridge error  median {ms(b.transit_error_median_s)} p99 "
                             f"{ms(b.transit_error_p99_s)} ms (transit - asked)")
    if r.engine_cpu_pct is not None:
        lines.append("")
        lines.append(f"engine process CPU while probing: {r.engine_cpu_pct:.1f} % of one core")
    for note in r.notes:
        lines.append(f"note: {note}")
    return "\n".join(lines)


# --------------------------------------------------------------------------- running


@dataclass(frozen=True, slots=True)
class Endpoint:
    """A host the probes run on: its name, namespace (None: this one) and address."""

    name: str
    netns: str | None
    address: str


@dataclass(frozen=True, slots=True)
class MeasureSetup:
    """Plain facts ``run_probes`` needs; ``measure`` builds it from a testbed.

    switch_netns, controller_port, plant_port: where to capture (the bridge namespace
    and its ports toward each host); asked: the impairment in force per direction;
    engine, ports: the shaping engine and its ``engines.Ports`` (for counters and CPU).
    """

    testbed: str
    controller: Endpoint
    plant: Endpoint
    switch_netns: str | None = None
    controller_port: str | None = None
    plant_port: str | None = None
    asked: Mapping[str, Impairment] | None = None
    engine: Any = None
    ports: Any = None
    trace_t0_ns: Mapping[str, int] | None = None  # per traced direction: the trace's zero


class _Proc:
    """A probe process we started: its Popen, its output file, and its log."""

    def __init__(self, role: str, netns: str | None, argv: list[str], out: Path) -> None:
        from nmpc_testbed.testbed.netns import run_in_netns

        self.role, self.out = role, out
        self.log = out.with_suffix(".log")
        kwargs: dict[str, Any] = dict(stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                      stderr=self.log.open("wb"), close_fds=True,
                                      start_new_session=True)
        try:
            if netns is None:
                self.popen = subprocess.Popen(argv, **kwargs)
            else:
                self.popen = run_in_netns(netns, argv, **kwargs)
        except FileNotFoundError:
            what = f"network namespace {netns!r}" if netns else f"program {argv[0]!r}"
            raise LabError(f"{role}: {what} does not exist") from None
        finally:
            kwargs["stderr"].close()

    def log_tail(self) -> str:
        try:
            lines = self.log.read_text(errors="replace").strip().splitlines()
        except OSError:
            return "(no log)"
        return " | ".join(lines[-3:]) or "(empty log)"

    def wait_ready(self, deadline: float) -> None:
        fd = self.popen.stdout.fileno()
        line = b""
        while not line.endswith(b"\n"):
            left = deadline - time.monotonic()
            if left <= 0:
                raise LabError(f"{self.role} did not get ready in time: {self.log_tail()}")
            ready, _, _ = select.select([fd], [], [], left)
            if ready:
                chunk = os.read(fd, 64)
                if not chunk:
                    code = self.popen.wait()
                    raise LabError(f"{self.role} exited at start (status {code}): "
                                   f"{self.log_tail()}")
                line += chunk
        if line.strip() != b"ready":
            raise LabError(f"{self.role} said {line!r} instead of ready")

    def stop(self, timeout_s: float = 5.0) -> None:
        if self.popen.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                self.popen.send_signal(signal.SIGTERM)
            try:
                self.popen.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self.popen.kill()
                self.popen.wait()
        for f in (self.popen.stdin, self.popen.stdout):
            if f:
                with contextlib.suppress(OSError):
                    f.close()

    def result(self) -> dict[str, Any]:
        import json

        try:
            return json.loads(self.out.read_text())
        except (OSError, ValueError):
            raise LabError(f"{self.role} left no results (status {self.popen.returncode}): "
                           f"{self.log_tail()}") from None


def _records(path: Path, columns: int) -> np.ndarray:
    data = np.fromfile(path, dtype="<i8") if path.exists() else np.empty(0, dtype="<i8")
    return data.reshape(-1, columns)


def _linger_s(asked: Mapping[str, Impairment] | None) -> float:
    """How long after the last send to keep listening for stragglers."""
    if not asked:
        return 2.0
    longest = 0.0
    for imp in asked.values():
        s = imp.delay_s + 4.0 * imp.jitter_s
        if imp.rate_bit_s and imp.limit_packets:
            # A full rate-limited queue drains in limit * MTU-size / rate.
            s += imp.limit_packets * (ETHERNET_MTU + ETHERNET_HEADER_BYTES) * 8 / imp.rate_bit_s
        longest = max(longest, s)
    return 0.5 + 1.5 * longest


def _warmup_s(asked: Mapping[str, Impairment] | None) -> float:
    """How long a sender may wait for ARP, which crosses both impaired directions."""
    if not asked:
        return 5.0
    rtt = sum(imp.delay_s + 4.0 * imp.jitter_s for imp in asked.values())
    return 3.0 + 5.0 * rtt


def _engine_snapshot(setup: MeasureSetup) -> tuple[dict | None, int | None, int | None]:
    if setup.engine is None or setup.ports is None:
        return None, None, None
    try:
        counters = setup.engine.counters(setup.ports)
    except Exception:  # noqa: BLE001 - counters are extra information, never a failure
        counters = None
    pid = None
    with contextlib.suppress(Exception):
        pid = setup.engine.health(setup.ports).get("pid")
    return counters, pid, procfs.cpu_ticks(pid) if pid else None


def _counter_delta(before: Mapping | None, after: Mapping | None) -> dict | None:
    if not before or not after:
        return None
    out = {}
    for d in DIRECTIONS:
        a, b = after.get(d) or {}, before.get(d) or {}
        out[d] = {k: int(v) - int(b.get(k, 0)) for k, v in a.items()
                  if isinstance(v, int | float) and not isinstance(v, bool)}
    return out


def check_probing(rate_pps: float, count: int, size: int, *, min_count: int = 1,
                  min_size: int = probe.HEADER_BYTES, size_note: str = "of UDP payload") -> None:
    """One ``ProfileError`` for a rate, count or probe size out of range."""
    if not 0 < rate_pps <= MAX_RATE_PPS:
        raise ProfileError("measure", "rate_pps", f"= {rate_pps:g} (allowed > 0..{MAX_RATE_PPS:g})")
    if count < min_count:
        raise ProfileError("measure", "count", f"= {count} (allowed >= {min_count})")
    if not min_size <= size <= MAX_UDP_PAYLOAD:
        raise ProfileError("measure", "size", f"= {size} (allowed {min_size}..{MAX_UDP_PAYLOAD} "
                           f"bytes {size_note})")


def run_probes(setup: MeasureSetup, rate_pps: float = DEFAULT_RATE_PPS,
               count: int = DEFAULT_COUNT, size: int = DEFAULT_SIZE, *,
               capture: bool = False, work_dir: Path | None = None) -> MeasureReport:
    """Probe both directions at once and compute the report (see the module docstring)."""
    check_probing(rate_pps, count, size)
    if capture and not (setup.switch_netns and setup.controller_port and setup.plant_port):
        raise LabError("--capture needs the testbed's switch namespace and bridge ports")
    if capture and importlib.util.find_spec("scapy") is None:
        raise LabError("--capture needs scapy, which is not installed: "
                       "pip install 'nmpc-testbed[capture]' (scripts/bootstrap.sh does)")
    own_dir = work_dir is None
    tmp = Path(tempfile.mkdtemp(prefix="nmpc-measure-")) if own_dir else Path(work_dir)
    tmp.mkdir(parents=True, exist_ok=True)
    run_id = secrets.randbits(63)
    py = [sys.executable, "-m", probe.__name__]
    ends = {"forward": (setup.controller, setup.plant), "backward": (setup.plant, setup.controller)}
    procs: list[_Proc] = []
    try:
        receivers = {}
        for d, (_src, dst) in ends.items():
            out = tmp / f"recv-{d}.json"
            receivers[d] = _Proc(f"{d} probe receiver on {dst.name}", dst.netns,
                                 [*py, "recv", "--bind", dst.address, "--port",
                                  str(PROBE_PORTS[d]), "--run-id", str(run_id),
                                  "--out", str(out)], out)
            procs.append(receivers[d])
        cap = None
        if capture:
            out = tmp / "capture.json"
            # Interface 0 is the controller's port, 1 the plant's (see bridge_transit).
            cap = _Proc("capture on the bridge ports", setup.switch_netns,
                        [*py, "capture", "--iface", setup.controller_port, "--iface",
                         setup.plant_port, "--port", str(PROBE_PORTS["forward"]), "--port",
                         str(PROBE_PORTS["backward"]), "--run-id", str(run_id),
                         "--out", str(out)], out)
            procs.append(cap)
        deadline = time.monotonic() + _READY_TIMEOUT_S
        for p in procs:
            p.wait_ready(deadline)
        senders = {}
        for d, (src, dst) in ends.items():
            out = tmp / f"send-{d}.json"
            senders[d] = _Proc(f"{d} probe sender on {src.name}", src.netns,
                               [*py, "send", "--dst", dst.address, "--port",
                                str(PROBE_PORTS[d]), "--direction", d, "--run-id", str(run_id),
                                "--rate-pps", repr(float(rate_pps)), "--count", str(count),
                                "--size", str(size), "--bind", src.address, "--start-ns",
                                "stdin", "--warmup-s", repr(_warmup_s(setup.asked)),
                                "--out", str(out)], out)
            procs.append(senders[d])
        deadline = time.monotonic() + _READY_TIMEOUT_S + _warmup_s(setup.asked)
        for d in DIRECTIONS:
            senders[d].wait_ready(deadline)
        before, engine_pid, ticks0 = _engine_snapshot(setup)
        # Both start together, shortly after the word reaches them.
        start_ns = time.time_ns() + 50_000_000
        for d in DIRECTIONS:
            senders[d].popen.stdin.write(f"start {start_ns}\n".encode())
            senders[d].popen.stdin.flush()
        duration_s = count / rate_pps
        wait_until = time.monotonic() + duration_s + 0.05 + 30.0
        for d in DIRECTIONS:
            try:
                senders[d].popen.wait(max(0.0, wait_until - time.monotonic()))
            except subprocess.TimeoutExpired:
                raise LabError(f"{senders[d].role} did not finish within {duration_s + 30:.0f} s: "
                               f"{senders[d].log_tail()}") from None
        # Engine CPU over the sending window (steady state), not the idle tail after it.
        ticks1 = procfs.cpu_ticks(engine_pid) if engine_pid else None
        elapsed_s = (time.time_ns() - start_ns) / 1e9
        time.sleep(_linger_s(setup.asked))
        after, _, _ = _engine_snapshot(setup)
        for p in procs:
            p.stop()
        sent = {d: senders[d].result() for d in DIRECTIONS}
        recv = {d: receivers[d].result() for d in DIRECTIONS}
        cap_result = cap.result() if cap else None
        cap_rows = _records(cap.out.with_suffix(".bin"), 4) if cap else None
        reports = {}
        records: dict[str, ProbeRecord] = {}
        got: dict[str, Achieved] = {}
        notes: list[str] = []
        for d, (src, dst) in ends.items():
            s, r = sent[d], recv[d]
            rows = _records(receivers[d].out.with_suffix(".bin"), 4)
            sent_at = _records(senders[d].out.with_suffix(".bin"), 1)[:, 0]
            records[d] = probe_record(sent_at, rows[:, 0], rows[:, 2])
            failed = np.array(s.get("failed_seqs", []), dtype=np.int64)
            if s["failed"] > len(failed):
                notes.append(f"{d}: more send failures than recorded seqs; loss may be overstated")
            sent_seqs = np.setdiff1d(np.arange(s["attempted"], dtype=np.int64), failed)
            stats = probe_stats(sent_seqs, rows[:, 0], rows[:, 1], rows[:, 2])
            asked = setup.asked.get(d) if setup.asked else None
            comparison = compare(stats, asked) if asked is not None else None
            span_s = (s["last_send_ns"] - s["first_send_ns"]) / 1e9
            lat = s["lateness_ns"]
            pacing = Pacing(median_s=lat["median"] / 1e9, p99_s=lat["p99"] / 1e9,
                            max_s=lat["max"] / 1e9, mean_s=lat["mean"] / 1e9,
                            achieved_pps=(s["sent"] - 1) / span_s if span_s > 0 else math.nan)
            bridge = None
            if cap_rows is not None:
                ingress, egress = (0, 1) if d == "forward" else (1, 0)
                bridge = bridge_transit(cap_rows[:, 0], cap_rows[:, 1], cap_rows[:, 2],
                                        cap_rows[:, 3], probe.DIRECTION_CODES[d], ingress,
                                        egress, asked.delay_s if asked else None)
            if r["rxq_overflow"]:
                notes.append(f"{d}: the probe receiver's own socket dropped {r['rxq_overflow']} "
                             "datagrams (counted as loss); measure at a lower rate")
            if abs(s["clock_step_ns"]) > 1_000_000:
                notes.append(f"{d}: the wall clock moved {s['clock_step_ns'] / 1e6:+.1f} ms "
                             "against the monotonic clock during the run; delays are off by "
                             "up to that")
            if s["stopped_early"]:
                notes.append(f"{d}: the sender was stopped early")
            if not s.get("neighbour_resolved", True):
                notes.append(f"{d}: {dst.address} was not resolved (ARP) before probing: the "
                             "first probes waited for it (delay) or were dropped (loss)")
            zero = (setup.trace_t0_ns or {}).get(d)
            if asked is not None and asked.delay_source is not None and \
                    asked.delay_source.kind == "trace" and zero is None:
                notes.append(f"{d}: the engine did not say when its trace started: the trace "
                             "is compared from the first probe's send")
            rec = records[d]
            got[d] = achieved(asked, rec.send_s(rec.first_send_ns if zero is None else zero),
                              rec.delay_s())
            tos = tuple(sorted({int(t) for t in np.unique(rows[:, 3]) if t >= 0}))
            reports[d] = DirectionReport(
                direction=d, sender=src.name, receiver=dst.name, stats=stats, pacing=pacing,
                send_failures=int(s["failed"]), receiver_overflow=int(r["rxq_overflow"]),
                tos_seen=tos, asked=asked, comparison=comparison, bridge=bridge)
        if cap_result and any(x for x in cap_result["kernel_drops"] if x > 0):
            notes.append(f"the capture missed packets (kernel drops per port "
                         f"{cap_result['kernel_drops']}): bridge figures are partial")
        cpu = None
        if ticks0 is not None and ticks1 is not None and elapsed_s > 0:
            cpu = 100.0 * (ticks1 - ticks0) / os.sysconf("SC_CLK_TCK") / elapsed_s
        return MeasureReport(
            testbed=setup.testbed, engine=getattr(setup.engine, "name", None),
            rate_pps=float(rate_pps), count=count, size_bytes=size, duration_s=duration_s,
            started_wall_ns=start_ns, forward=reports["forward"], backward=reports["backward"],
            engine_counters=_counter_delta(before, after),
            engine_cpu_pct=None if cpu is None else round(cpu, 2),
            capture=cap_result, notes=tuple(notes), records=records, achieved=got,
            trace_t0_ns=setup.trace_t0_ns or None)
    finally:
        for p in procs:
            p.stop(timeout_s=2.0)
        if own_dir:
            shutil.rmtree(tmp, ignore_errors=True)


def plot_report(r: MeasureReport, path: Path | str) -> Path:
    """``measure --plot``: per direction the measured one-way delays' CDF over the
    source's (a trace: its delays at the send times; parametric: netem's model)."""
    if r.records is None or r.achieved is None:
        raise LabError("--plot: this report kept no per-probe records")
    data = {}
    for d in DIRECTIONS:
        rec = r.records[d]
        # A trace's times count from its own zero, as the achieved figures did.
        zero = (r.trace_t0_ns or {}).get(d, rec.first_send_ns)
        data[d] = (r.direction(d).asked, rec.send_s(zero), rec.delay_s())
    return plot_cdfs(Path(path), panels_of(r.achieved, data),
                     f"testbed {r.testbed} ({r.engine}): {r.count} probes each way at "
                     f"{r.rate_pps:g} pps, asked against achieved")


# --------------------------------------------------------------------------- testbed


def setup_for_testbed(name: str) -> MeasureSetup:
    """The probe ends, bridge ports, engine and impairment in force of a running testbed.

    The impairment is what the engine reads back now (not what the state file asked),
    so a measurement is compared with what is really in force.
    """
    from nmpc_testbed.testbed.engines import engine_by_name
    from nmpc_testbed.testbed.state import load_state

    st = load_state(name)
    if st.status != "ready" or st.engine is None:
        raise LabError(f"testbed {name!r} is {st.status!r}, not ready: `nmpc-testbed down "
                       f"--name {name}` and `up` again")
    ends = []
    for h in (st.controller, st.plant):
        if h.netns is None:
            raise LabError(f"testbed {name!r}: host {h.name!r} is physical (NIC {h.nic}), another "
                           "machine; measure runs its probes in the hosts' namespaces, so it "
                           "needs both hosts virtual")
        ends.append(Endpoint(h.name, h.netns, h.ip))
    engine = engine_by_name(st.engine)
    ports = st.ports
    health = engine.health(ports)
    if not health.get("ok", False):
        raise LabError(f"testbed {name!r}: the {engine.name} engine is not healthy "
                       f"({health.get('detail', 'no detail')}); `nmpc-testbed status --name {name}`")
    asked = engine.read_back(ports)
    t0 = health.get("trace_t0_ns") or {}
    return MeasureSetup(testbed=name, controller=ends[0], plant=ends[1],
                        switch_netns=st.switch_netns, controller_port=st.controller.port,
                        plant_port=st.plant.port, asked=asked, engine=engine, ports=ports,
                        trace_t0_ns={d: int(v) for d, v in t0.items() if v is not None}
                        if isinstance(t0, Mapping) else None)


def measure(name: str = "nt", rate_pps: float = DEFAULT_RATE_PPS, count: int = DEFAULT_COUNT,
            size: int = DEFAULT_SIZE, *, capture: bool = False) -> MeasureReport:
    """Measure the running testbed ``name``: probes both ways, compared with its profile."""
    return run_probes(setup_for_testbed(name), rate_pps, count, size, capture=capture)


def required_count(rate_pps: float, count: int | None, duration_s: float | None) -> int:
    """The probe count from ``--count`` or ``--duration`` (exactly one may be given)."""
    if count is not None and duration_s is not None:
        raise ProfileError("measure", "count", "give --count or --duration, not both")
    if duration_s is not None:
        if duration_s <= 0:
            raise ProfileError("measure", "duration", f"= {duration_s:g} (allowed > 0)")
        return max(1, math.ceil(duration_s * rate_pps))
    return DEFAULT_COUNT if count is None else count


__all__ = [
    "CLOCK_NOTE", "PROBE_PORTS", "Achieved", "BridgeTransit", "CdfPanel", "Comparison",
    "DelayStats", "ProbeRecord", "achieved", "check_probing", "format_achieved",
    "forward_filled", "json_safe", "ks_two_sample", "netem_model", "panels_of", "plot_cdfs",
    "plot_report", "probe_record", "record_paths", "replay_profile", "trace_csv",
    "write_record",
    "DirectionReport", "Endpoint", "LossVerdict", "MeasureReport", "MeasureSetup", "Pacing",
    "ProbeStats", "bridge_transit", "compare", "format_report", "loss_verdict", "measure",
    "count_inversions", "probe_stats", "required_count", "run_probes", "setup_for_testbed",
    "wilson_interval",
]
