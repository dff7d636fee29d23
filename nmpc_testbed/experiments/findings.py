"""The paper's findings, each judged on a reproduction's runs with a 95 % confidence interval.

A finding is a claim about how one condition compares with another (the MPC's RSS under a
forward delay against the PID's, ISE at N = 5 against N = 30, ...). Every comparison is
made on the log of the metric (RSS and ISE span orders of magnitude, and "hurts more"
is a ratio), or on the metric itself where it is a time or a slope. How sure a value is:

- a point with seeds (a random profile: loss, jitter, traffic): the mean over its seeds,
  its standard error and n - 1 degrees of freedom;
- a point without (delays only) in sim: the sim is deterministic there, so its one run
  is exact (no spread; seeds would all give the same run);
- such a point in the lab: one run, whose spread is the lab's own noise, measured on
  every lab run against its sim twin (the same case and seed, replaying the run's own
  timing, ``labrun.twin_timing``; the spread of log(lab / twin) around its mean:
  ``LabNoise``).

Two points with the same seeds are compared seed by seed (paired); otherwise their
standard errors add (Welch). A comparison *holds* if its 95 % interval lies wholly on
the claimed side, *fails* if wholly on the other, and is *unclear* otherwise. A finding
is *reproduced* when every comparison it needs holds, *not reproduced* when one fails,
and *inconclusive* otherwise. The rules are fixed in this module, the same for every
configuration and mode, and written beside each verdict.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any

REPRODUCED, NOT_REPRODUCED, INCONCLUSIVE, REPORTED = (
    "reproduced", "not reproduced", "inconclusive", "reported")
FLAT = math.log(1.10)  # "flat": within 10 %
PHASE_SHIFT_MIN_S = 0.005  # a lag this long is a shift, not rounding (2.5 robot ticks)


def t95(dof: float) -> float:
    """The two-sided 95 % quantile of Student's t (1.96 for infinite dof)."""
    if math.isinf(dof):
        return 1.959963984540054
    if not dof > 0:
        return math.inf
    from scipy.stats import t

    return float(t.ppf(0.975, dof))


# --------------------------------------------------------------------------- estimates


@dataclass(frozen=True)
class LabNoise:
    """The lab's run-to-run noise: the spread of (lab - twin) over paired runs, for the
    log of RSS/ISE (``log_sd``) and for the phase lag in seconds (``lag_sd``)."""

    log_sd: float
    log_dof: int
    lag_sd: float
    lag_dof: int
    n: int

    @classmethod
    def of(cls, pairs: Iterable[tuple[dict[str, Any], dict[str, Any]]],
           metric_of: Callable[[dict[str, Any]], str]) -> LabNoise:
        """From (lab row, twin row) pairs of points without seeds."""
        logs, lags = [], []
        for lab, twin in pairs:
            m = metric_of(lab)
            a, b = lab.get(m), twin.get(m)
            if a and b and a > 0 and b > 0:
                logs.append(math.log(a) - math.log(b))
            la, lb = lab.get("phase_lag_s"), twin.get("phase_lag_s")
            if la is not None and lb is not None:
                lags.append(la - lb)
        return cls(_sd(logs), len(logs) - 1, _sd(lags), len(lags) - 1, len(logs))


def _sd(v: Sequence[float]) -> float:
    if len(v) < 2:
        return math.inf
    m = sum(v) / len(v)
    return math.sqrt(sum((x - m) ** 2 for x in v) / (len(v) - 1))


@dataclass(frozen=True)
class Estimate:
    """A point's value (log metric, or seconds), the variance of that value and its
    degrees of freedom (inf: exact), per seed for pairing."""

    value: float
    var: float
    dof: float
    by_seed: dict[int, float] = field(default_factory=dict)
    pooled: bool = False  # var is the lab's noise (one estimate shared by every such point)

    @property
    def n(self) -> int:
        return max(1, len(self.by_seed))


def estimate(rows: Sequence[dict[str, Any]], key: str, *, log: bool, noise: LabNoise | None
             ) -> Estimate | None:
    """The estimate of one point from its runs (see the module docstring); None if no
    run has the value."""
    vals = {r.get("seed", 0): r[key] for r in rows if r.get(key) is not None
            and (not log or r[key] > 0)}
    if not vals:
        return None
    x = {s: (math.log(v) if log else float(v)) for s, v in vals.items()}
    n = len(x)
    mean = sum(x.values()) / n
    random = any(r.get("random") for r in rows)
    if n >= 2:
        var = sum((v - mean) ** 2 for v in x.values()) / (n - 1) / n
        return Estimate(mean, var, n - 1, x)
    if not random and noise is None:  # sim, deterministic: exact
        return Estimate(mean, 0.0, math.inf, x)
    if not random and noise is not None:  # lab, one run: the lab's own noise
        sd, dof = (noise.log_sd, noise.log_dof) if log else (noise.lag_sd, noise.lag_dof)
        return Estimate(mean, sd * sd, float(max(dof, 0)), x, pooled=True)
    return Estimate(mean, math.inf, 0.0, x)  # one seed of a random point: no spread known


@dataclass(frozen=True)
class Interval:
    value: float
    low: float
    high: float

    def holds(self, above: float = 0.0) -> bool:
        return self.low > above

    def fails(self, above: float = 0.0) -> bool:
        return self.high < above


def _welch(parts: Sequence[tuple[float, float]]) -> float:
    """Welch-Satterthwaite degrees of freedom of a sum of (variance, dof) terms."""
    total = sum(v for v, _ in parts)
    if total == 0:
        return math.inf
    if any(math.isinf(v) for v, _ in parts):
        return 0.0
    denominator = sum(v * v / d for v, d in parts if v > 0 and not math.isinf(d))
    if any(v > 0 and d == 0 for v, d in parts):
        return 0.0
    return math.inf if denominator == 0 else total * total / denominator


def _interval(value: float, var: float, dof: float) -> Interval:
    if math.isinf(var) or (var > 0 and dof <= 0):
        return Interval(value, -math.inf, math.inf)
    half = t95(dof) * math.sqrt(var) if var > 0 else 0.0
    return Interval(value, value - half, value + half)


def _difference(a: Estimate, b: Estimate) -> tuple[float, float, float]:
    """(a - b, its variance, its dof): paired by seed where both have the same two or
    more seeds; else the variances add (Welch; two points on the lab's noise share its
    one estimate, and its dof)."""
    if a.n >= 2 and a.by_seed.keys() == b.by_seed.keys():
        d = [a.by_seed[s] - b.by_seed[s] for s in a.by_seed]
        mean = sum(d) / len(d)
        return mean, sum((x - mean) ** 2 for x in d) / (len(d) - 1) / len(d), len(d) - 1
    if a.pooled and b.pooled:
        return a.value - b.value, a.var + b.var, a.dof
    return a.value - b.value, a.var + b.var, _welch([(a.var, a.dof), (b.var, b.dof)])


def difference(a: Estimate, b: Estimate) -> Interval:
    """a - b with its 95 % interval."""
    return _interval(*_difference(a, b))


def mean_difference(pairs: Sequence[tuple[Estimate, Estimate]]) -> Interval:
    """The mean of several (a - b) with its 95 % interval."""
    parts = [_difference(a, b) for a, b in pairs]
    k = len(parts)
    var = sum(v for _, v, _ in parts) / (k * k)
    dof = _welch([(v / (k * k), d) for _, v, d in parts])
    return _interval(sum(x for x, _, _ in parts) / k, var, dof)


def slope(points: Sequence[tuple[float, float]]) -> Interval | None:
    """The least-squares slope of y on x with its 95 % interval (n - 2 dof)."""
    n = len(points)
    if n < 3:
        return None
    mx = sum(x for x, _ in points) / n
    my = sum(y for _, y in points) / n
    sxx = sum((x - mx) ** 2 for x, _ in points)
    if sxx == 0:
        return None
    b = sum((x - mx) * (y - my) for x, y in points) / sxx
    ssr = sum((y - my - b * (x - mx)) ** 2 for x, y in points)
    return _interval(b, ssr / (n - 2) / sxx, n - 2)


# --------------------------------------------------------------------------- verdicts


@dataclass
class Check:
    """One comparison a finding needs: ``need`` "holds" (its interval must lie on the
    claimed side), or "not fails" (it only must not lie wholly on the other side)."""

    what: str
    interval: Interval | None
    above: float = 0.0
    below: float | None = None  # an equivalence: within (above, below)
    need: str = "holds"
    ratio: bool = True  # show exp(): a ratio of metrics

    def state(self) -> str:
        iv = self.interval
        if iv is None:
            return "unclear"
        if self.below is not None:
            if iv.low > self.above and iv.high < self.below:
                return "holds"
            if iv.low > self.below or iv.high < self.above:
                return "fails"
            return "unclear"
        if iv.holds(self.above):
            return "holds"
        if iv.fails(self.above):
            return "fails"
        return "unclear"

    def text(self, scale: float = 1.0, unit: str = "") -> str:
        iv = self.interval
        if iv is None:
            return f"{self.what}: n/a"

        def f(x: float) -> str:
            if math.isinf(x):
                return "inf" if x > 0 else ("0" if self.ratio else "-inf")
            return f"{math.exp(x):.3g}" if self.ratio else f"{x * scale:.3g}"

        if iv.low == iv.high:
            return f"{self.what} {f(iv.value)}{unit}"
        return f"{self.what} {f(iv.value)}{unit} [{f(iv.low)}, {f(iv.high)}]"


def verdict(checks: Sequence[Check]) -> str:
    states = [c.state() for c in checks]
    if not checks or any(c.interval is None for c in checks if c.need == "holds"):
        return INCONCLUSIVE
    if any(s == "fails" for s in states):
        return NOT_REPRODUCED
    if all(s == "holds" for c, s in zip(checks, states, strict=True) if c.need == "holds"):
        return REPRODUCED
    return INCONCLUSIVE


@dataclass
class Judged:
    """A finding's verdict in one mode, and the numbers that decided it."""

    verdict: str
    numbers: str


@dataclass
class Finding:
    claim: str
    figure: str
    configuration: str
    rule: str
    judged: dict[str, Judged] = field(default_factory=dict)  # by mode: sim, lab, twins


# --------------------------------------------------------------------------- the findings


@dataclass(frozen=True)
class Selection:
    """Which runs a configuration's finding reads: the MPC's (compensation, reference)
    and each baseline's (label, compensation)."""

    mpc: tuple[str, str]
    baselines: tuple[tuple[str, str], ...]


def _pick(rows: Sequence[dict[str, Any]], **where: Any) -> list[dict[str, Any]]:
    return [r for r in rows if all(r.get(k) == v for k, v in where.items())]


def _mpc(rows, sel: Selection, **where) -> list[dict[str, Any]]:
    return _pick(rows, controller="mpc", compensation=sel.mpc[0], reference=sel.mpc[1], **where)


def _baseline(rows, label: str, compensation: str, **where) -> list[dict[str, Any]]:
    return _pick(rows, controller=label, compensation=compensation, **where)


def _est(rows, key: str, noise: LabNoise | None, log: bool = True) -> Estimate | None:
    return estimate(rows, key, log=log, noise=noise) if rows else None


def _diff(a: Estimate | None, b: Estimate | None) -> Interval | None:
    return None if a is None or b is None else difference(a, b)


def _judged(checks: Sequence[Check], extra: str = "") -> Judged:
    return Judged(verdict(checks), "; ".join([c.text() for c in checks] + ([extra] if extra else [])))


def horizon(rows, sel: Selection, noise) -> Judged:
    ns = sorted({r["horizon"] for r in _mpc(rows, sel)})
    est = {n: _est(_mpc(rows, sel, horizon=n), "ise_rad2", noise) for n in ns}
    if 30 not in est or 5 not in est:
        return Judged(INCONCLUSIVE, "no run at N = 5 or N = 30")
    checks = [Check("ISE(5)/ISE(30)", _diff(est[5], est[30]))]
    checks += [Check(f"ISE({n})/ISE(30)", _diff(est[n], est[30]), above=-FLAT, below=FLAT)
               for n in ns if n > 30]
    return _judged(checks)


def overshoot(rows, sel: Selection, noise) -> Judged:
    runs = [r for r in _mpc(rows, sel, horizon=30) if r.get("steps")]
    if not runs:
        return Judged(INCONCLUSIVE, "no multi-step run at N = 30")
    steps = [s for r in runs for s in r["steps"]]
    over = slope([(abs(s["size_rad"]), s["overshoot_pct"]) for s in steps])
    late = slope([(abs(s["size_rad"]), s["delay_s"] * 1e3) for s in steps
                  if s.get("delay_s") is not None])
    checks = [Check("overshoot slope [%/rad]", over, ratio=False),
              Check("half-step time slope [ms/rad]", late, ratio=False)]
    sizes = "; ".join(f"{abs(s['size_rad']):.2g} rad: {s['overshoot_pct']:.1f} %"
                      for s in sorted(steps, key=lambda s: abs(s["size_rad"])))
    return _judged(checks, sizes)


def phase_shift(rows, sel: Selection, noise) -> Judged:
    e = _est(_mpc(rows, sel), "phase_lag_s", noise, log=False)
    iv = None if e is None else _interval(e.value, e.var, e.dof)
    c = Check("lag", iv, above=PHASE_SHIFT_MIN_S, ratio=False)
    return Judged(verdict([c]), c.text(scale=1e3, unit=" ms"))


def beats(rows, sel: Selection, noise, label: str, compensation: str, channel: str) -> Judged:
    delays = sorted({r["delay_ms"] for r in rows if r.get("channel") == channel and r["delay_ms"] > 0})
    checks = []
    for d in delays:
        a = _est(_mpc(rows, sel, channel=channel, delay_ms=d), "rss_rad2", noise)
        b = _est(_baseline(rows, label, compensation, channel=channel, delay_ms=d), "rss_rad2", noise)
        iv = _diff(b, a)  # the baseline's RSS over the MPC's: > 1 is the claim
        checks.append(Check(f"{d} ms: RSS({label})/RSS(MPC)", iv))
    if not checks:
        return Judged(INCONCLUSIVE, f"no {channel} delay > 0")
    return _judged(checks)


def _trend(points: Sequence[tuple[Any, Estimate | None]], name: Callable[[Any], str]
           ) -> list[Check]:
    """The ends compared (the claim: the last point's RSS over the first's), and every
    step between neighbours, which must not go the other way."""
    pts = [(x, e) for x, e in points if e is not None]
    if len(pts) < 2:
        return [Check(f"RSS({name(points[-1][0])})/RSS({name(points[0][0])})", None)]
    checks = [Check(f"RSS({name(pts[-1][0])})/RSS({name(pts[0][0])})", _diff(pts[-1][1], pts[0][1]))]
    for (x0, e0), (x1, e1) in zip(pts[:-1], pts[1:], strict=True):
        if (x0, x1) != (pts[0][0], pts[-1][0]):
            checks.append(Check(f"step {name(x0)} -> {name(x1)}", _diff(e1, e0), need="not fails"))
    return checks


def split(rows, sel: Selection, noise) -> Judged:
    fs = sorted({r["forward_delay_ms"] for r in _mpc(rows, sel)})
    pts = [(f, _est(_mpc(rows, sel, forward_delay_ms=f), "rss_rad2", noise)) for f in fs]
    if len(pts) < 2:
        return Judged(INCONCLUSIVE, "fewer than two splits")
    return _judged(_trend(pts, lambda f: f"{f}/{300 - f}"))


def loss_rises(rows, sel: Selection, noise) -> Judged:
    checks = []
    zero = _est(_mpc(rows, sel, loss_pct=0), "rss_rad2", noise)
    for d in ("forward", "backward"):
        ps = sorted({r["loss_pct"] for r in _mpc(rows, sel, loss_direction=d) if r["loss_pct"] > 0})
        pts = [(0, zero)] + [(p, _est(_mpc(rows, sel, loss_direction=d, loss_pct=p), "rss_rad2", noise))
                             for p in ps]
        checks += _trend(pts, lambda p, d=d: f"{d} {p} %")
    return _judged(checks)


def backward_worse(rows, sel: Selection, noise) -> Judged:
    ps = sorted({r["loss_pct"] for r in _mpc(rows, sel) if r.get("loss_pct")})
    pairs, parts = [], []
    for p in ps:
        b = _est(_mpc(rows, sel, loss_direction="backward", loss_pct=p), "rss_rad2", noise)
        f = _est(_mpc(rows, sel, loss_direction="forward", loss_pct=p), "rss_rad2", noise)
        if b is not None and f is not None:
            pairs.append((b, f))
            parts.append(Check(f"{p} %", difference(b, f)).text())
    if not pairs:
        return Judged(INCONCLUSIVE, "no loss rate with both channels")
    c = Check("RSS(backward)/RSS(forward), geometric mean over the rates", mean_difference(pairs))
    return Judged(verdict([c]), c.text() + " (per rate: " + "; ".join(parts) + ")")


def delay_loss(rows, sel: Selection, noise) -> Judged:
    a = _est(_mpc(rows, sel, loss_pct=5), "rss_rad2", noise)
    b = _est(_mpc(rows, sel, loss_pct=0), "rss_rad2", noise)
    return _judged([Check("RSS(100/100 + 5 %)/RSS(100/100)", _diff(a, b))])


def traffic(rows, sel: Selection, noise, label: str, compensation: str) -> Judged:
    a = _est(_mpc(rows, sel), "rss_rad2", noise)
    b = _est(_baseline(rows, label, compensation), "rss_rad2", noise)
    return _judged([Check(f"RSS({label})/RSS(MPC)", _diff(b, a))])


@dataclass(frozen=True)
class Claim:
    """A finding of the paper: the experiment it reads, its text and rule, and how it is
    judged (``judge(rows, selection, noise) -> Judged``)."""

    experiment: str
    figure: str
    claim: str
    rule: str
    judge: Callable[..., Judged]


def claims(baselines: Sequence[tuple[str, str]]) -> list[Claim]:
    """Every finding of the paper, in its order; the MPC-vs-PID ones once per baseline
    (``(label, text)``: pid, pid-tuned)."""
    out = [
        Claim("horizon", "Fig. 4", "ISE falls with the horizon, then is flat from N ~ 30",
              "ISE(5)/ISE(30) > 1, and ISE(N)/ISE(30) within 10 % for every N > 30", horizon),
        Claim("multistep", "Fig. 5", "Overshoot and response delay grow with the step size "
              "(100/100 ms)", "slopes over the step size of the overshoot and of the time to "
              "half the step > 0 (the run's steps)", overshoot),
        Claim("sine", "Fig. 6", "A persistent phase shift: the arm lags the sine (100/100 ms)",
              f"MPC's lag behind the sine after its first period > "
              f"{PHASE_SHIFT_MIN_S * 1e3:g} ms", phase_shift),
    ]
    for i, (label, text) in enumerate(baselines):
        for channel in ("forward", "backward"):
            out.append(Claim("delay", "Fig. 7", f"MPC beats {text} under {channel}-only delay",
                             f"RSS({label})/RSS(MPC) > 1 at every {channel} delay > 0",
                             _bind(beats, i, channel=channel)))
    out += [
        Claim("split", "Fig. 8", "At a constant 300 ms RTT, the larger the forward share, the "
              "larger the RSS", "RSS(300/0)/RSS(0/300) > 1, and no step toward forward "
              "lowers RSS", split),
        Claim("loss", "Fig. 9", "RSS rises with the loss rate, in both channels",
              "per channel RSS(top rate)/RSS(0 %) > 1, and no step up in loss lowers RSS",
              loss_rises),
        Claim("loss", "Fig. 9", "Backward loss hurts more than forward loss",
              "RSS(backward)/RSS(forward) > 1, geometric mean over the loss rates",
              backward_worse),
        Claim("delay-loss", "Fig. 10", "Delay plus 5 % loss is worse than the delay alone",
              "RSS(100/100 + 5 %)/RSS(100/100) > 1", delay_loss),
    ]
    for i, (label, text) in enumerate(baselines):
        out.append(Claim("traffic", "Fig. 7c", f"MPC beats {text} under background traffic",
                         f"RSS({label})/RSS(MPC) > 1", _bind(traffic, i)))
    return out


def _bind(fn: Callable[..., Judged], baseline: int, **kw: Any) -> Callable[..., Judged]:
    """The judge of one baseline (by position in the selection's baselines)."""
    def judge(rows, sel: Selection, noise) -> Judged:
        label, compensation = sel.baselines[baseline]
        return fn(rows, sel, noise, label, compensation, **kw)
    return judge
