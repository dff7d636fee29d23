"""Rehearse a node's packet path just before the next packet is due (cache warming).

A node of the loop handles one packet every 50 ms and sleeps in between. On a machine
whose caches and branch predictors are shared (a VM here), that sleep leaves the code
cold: one controller step measured 0.3 ms back to back and 0.7 ms after 50 ms asleep.
So a node rehearses: shortly before the next packet is due, it runs its packet path on
an understudy (a second core of the same kind, fed the last real datagram) and throws
the result away. The real packet then finds the code warm. The real core never sees
the rehearsal, so what the loop computes is unchanged; only its timing is.

``ArrivalForecast`` says when the next packet is due: the packets of the loop come at
a fixed period (the plant's state period), so the median interval predicts the next
one. A stream that is not regular enough (jitter comparable to the lead) gets no
forecast, and so no rehearsal: one that lands on the real packet would delay it.
Pure: no clock of its own, no I/O.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable

DEFAULT_LEAD_S = 0.001
MIN_INTERVALS = 4


class ArrivalForecast:
    """When the next packet of a periodic stream is due, from the arrival times so far.

    ``lead_ns``: how long before the due time the rehearsal runs; the stream is taken as
    regular when the median deviation of its intervals from their median is below half
    of it (a rehearsal then almost never meets the real packet).
    """

    def __init__(self, lead_ns: int, keep: int = 16) -> None:
        if lead_ns <= 0:
            raise ValueError(f"lead_ns must be > 0, got {lead_ns}")
        self.lead_ns = lead_ns
        self._arrivals: deque[int] = deque(maxlen=keep + 1)
        self._period_ns: int | None = None

    def arrived(self, t_ns: int) -> None:
        if self._arrivals and t_ns <= self._arrivals[-1]:
            return
        self._arrivals.append(t_ns)
        self._period_ns = self._regular_period()

    def _regular_period(self) -> int | None:
        a = self._arrivals
        intervals = sorted(a[i + 1] - a[i] for i in range(len(a) - 1))
        if len(intervals) < MIN_INTERVALS:
            return None
        period = intervals[len(intervals) // 2]
        spread = sorted(abs(i - period) for i in intervals)[len(intervals) // 2]
        # A lost packet doubles one interval: the medians look past it.
        if period <= 2 * self.lead_ns or 2 * spread >= self.lead_ns:
            return None
        return period

    def due_ns(self, now_ns: int) -> int | None:
        """The first due time after ``now_ns`` (a lost packet skips a period); None: no
        forecast (too few arrivals, or not regular)."""
        if self._period_ns is None:
            return None
        last, period = self._arrivals[-1], self._period_ns
        due = last + period
        if due <= now_ns:
            due += ((now_ns - due) // period + 1) * period
        return due


class Rehearsal:
    """Runs ``rehearse(datagram)`` once per forecast due time, ``lead`` before it."""

    def __init__(self, rehearse: Callable[[bytes], object], lead_s: float = DEFAULT_LEAD_S) -> None:
        self.forecast = ArrivalForecast(round(lead_s * 1e9))
        self._rehearse = rehearse
        self._last: bytes | None = None
        self._done_for: int | None = None
        self.count = 0

    def arrived(self, datagram: bytes, t_ns: int) -> None:
        """A real packet was accepted at ``t_ns`` (monotonic)."""
        self._last = datagram
        self.forecast.arrived(t_ns)

    def _planned(self, now_ns: int) -> int | None:
        """The due time the next rehearsal is for; None: none planned."""
        due = self.forecast.due_ns(now_ns)
        if due is None or self._last is None or due == self._done_for:
            return None
        return due

    def wait_s(self, now_ns: int) -> float | None:
        """Seconds until the next rehearsal (0: now); None: none planned."""
        due = self._planned(now_ns)
        if due is None:
            return None
        return max(0.0, (due - self.forecast.lead_ns - now_ns) / 1e9)

    def run_if_due(self, now_ns: int) -> bool:
        """Rehearse if it is time; True if it ran. One found late (less than half the
        lead before the packet: the node was busy) is skipped, not run into the packet."""
        due = self._planned(now_ns)
        lead = self.forecast.lead_ns
        if due is None or due - lead > now_ns:
            return False
        self._done_for = due
        if due - now_ns < lead // 2:
            return False
        self._rehearse(self._last)
        self.count += 1
        return True
