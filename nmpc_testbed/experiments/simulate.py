"""``sim`` mode: the real nodes, packets and controller against a modelled plant and network.

One process, discrete time, deterministic for a seed, no root. What is real: the
controller (MPC with its solver, or PID), both nodes' logic (``ControllerCore``,
``PlantCore``: buffers, compensation, watchdog), the packet encoding and
authentication (``wire``). What is modelled: the robot (the mock's joint physics at
500 Hz) and each direction of the network (``channel.Channel``: netem's semantics,
the same class the lab's userspace engine uses).

The robot's state reaches the plant old: a UR (and the mock) streams it once per 2 ms
control cycle, and the plant samples on a clock of its own, so what it reads was the
robot's state a fraction of a cycle before (in the lab a constant for each run, set by
the phase of the two clocks: 0.5-2.1 ms measured on the mock, ``loop.robot_state_age_ms``
in a lab run's metrics). The sim sends the state ``robot_state_age_s`` before the
sample (default: half a cycle, the mean over phases), between the robot's two ticks
around it; nothing in the loop knows, as nothing in the lab does.

Background traffic (the profile's ``[[traffic]]``): each UDP generator's datagrams, on
the schedule the lab's generators keep (``network.background``), are offered to the channel
they cross (toward the plant host: forward; toward the controller host: backward), so
they take their share of a rate-limited queue as in the lab; they are not delivered
anywhere. TCP has no model here (its congestion control is the point): a clear error.

Paired randomness (``nmpc_testbed.network.pairing``): each loop packet is offered to its
channel with its key (kind, and state periods from t = 0), drawn from streams seeded by
``seed``, so a lab run with the same seed on the userspace engine loses and delays the
same packets; background datagrams draw from the channels' own streams.
``SimResult.fates`` has each loop packet's fate (``channel.FATE_COLUMNS``). A trace's
zero is the motion's (t = 0).

Timeline: the loop runs from ``-warmup_s`` (robot at rest, reference at its start) so
it is closed before the reference moves at t = 0; the trace covers [0, duration]. The
samples fall on the marks t = k x state period, or ``sample_lead_s`` before them (a lab
run's twin: its plant node samples ahead of the marks).
Within a tick, every packet due by then is delivered first (in release order; the
controller answers at the packet's own arrival time), then the plant applies its
command for the tick and, every state period, samples and sends the state.
"""

from __future__ import annotations

import heapq
import random
from dataclasses import dataclass, field

import numpy as np

from nmpc_testbed import wire
from nmpc_testbed.config.profiles import Impairment, Profile
from nmpc_testbed.core.ethernet import UDP_OVERHEAD_BYTES
from nmpc_testbed.experiments.metrics import Trace
from nmpc_testbed.motion.references import Reference
from nmpc_testbed.network.channel import Channel
from nmpc_testbed.network.limits import peak_pps, resolve_limits
from nmpc_testbed.network.pairing import RunClock
from nmpc_testbed.nodes.controller import ControllerCore
from nmpc_testbed.nodes.guard import PluginHungError
from nmpc_testbed.nodes.plant import PlantCore
from nmpc_testbed.nodes.settings import LoopSettings, make_controller
from nmpc_testbed.robot.base import JointState, SpeedCommander
from nmpc_testbed.robot.simulated import SimulatedRobot

WARMUP_S = 1.0
# How old the robot's state is when the plant samples it: half of the UR's 2 ms cycle.
ROBOT_STATE_AGE_S = 0.001


@dataclass(frozen=True)
class SimResult:
    trace: Trace
    controller_columns: dict[str, np.ndarray]
    counters: dict
    status_counts: dict[str, int]
    clock: dict
    # Why the controller node ended before the run did (a plug-in hung for good), or None.
    error: str | None = None
    # Per direction, one row per loop packet (network.channel.FATE_COLUMNS).
    fates: dict[str, list[tuple]] = field(default_factory=dict)


@dataclass(order=True)
class _InFlight:
    release_ns: int
    order: int
    direction: str = field(compare=False)
    data: bytes = field(compare=False)


def max_age_ns(profile: Profile) -> int:
    """How old a genuine packet may be on arrival: the worst delay the profile can make."""
    def worst(imp: Impairment) -> float:
        if imp.delay_source is not None:
            return imp.delay_source.max_delay_s
        return imp.delay_s + 4.0 * imp.jitter_s
    steps = [profile.forward, profile.backward] + [
        d for st in profile.schedule for d in (st.forward, st.backward)]
    return round((max(worst(d) for d in steps) + 1.0) * 1e9)


def background_packets(profile: Profile, start_ns: int, end_ns: int, *, controller: str = "ctl",
                       plant: str = "plant", seed: int = 0) -> dict[str, list[tuple[int, int]]]:
    """(send time, L2 bytes) of every background datagram, per channel, in time order."""
    from nmpc_testbed.core.errors import ProfileError
    from nmpc_testbed.network.background import generator_seed, send_offsets_s, udp_rate_pps

    out: dict[str, list[tuple[int, int]]] = {"forward": [], "backward": []}
    base = profile.seed if profile.seed is not None else seed
    for i, tr in enumerate(profile.traffic):
        if tr.kind == "tcp-bulk":
            raise ProfileError(profile.source, f"traffic[{i}].kind", "tcp-bulk has no model in "
                               "sim (its congestion control is what it measures): run it in the lab")
        direction = {plant: "forward", controller: "backward"}.get(tr.destination)
        if direction is None:
            continue  # to a traffic host: it leaves by that host's port, not a shaped one
        t0 = start_ns + round(tr.start_s * 1e9)
        size = tr.size_bytes + UDP_OVERHEAD_BYTES
        for off in send_offsets_s(tr.kind, udp_rate_pps(tr), tr.on_s, tr.off_s,
                                  generator_seed(base, i)):
            t = t0 + round(off * 1e9)
            if t > end_ns:
                break
            out[direction].append((t, size))
    for packets in out.values():
        packets.sort()
    return out


def _aged(now: JointState, before: JointState, lag: float, tick_s: float) -> JointState:
    """The robot's state ``lag`` ticks before ``now``, within the tick since ``before``:
    exact while the acceleration is constant over the tick (it is, but for a joint that
    comes to rest within it)."""
    if lag == 0.0:
        return now
    back = lag * tick_s
    accel = (now.qd_rad_s - before.qd_rad_s) / tick_s
    # The robot's clock starts at 0 with the run: its first state is from then.
    return JointState(max(0.0, now.robot_time_s - back),
                      now.q_rad - back * now.qd_rad_s + 0.5 * back * back * accel,
                      now.qd_rad_s - back * accel)


def _flip_bit(data: bytes, rng: random.Random) -> bytes:
    b = bytearray(data)
    i = rng.randrange(len(b) * 8)
    b[i // 8] ^= 1 << (i % 8)
    return bytes(b)


def simulate(reference: Reference, profile: Profile, settings: LoopSettings, *,
             duration_s: float, seed: int = 0, warmup_s: float = WARMUP_S,
             controller=None, skip_idle_ticks: bool = True,
             robot_state_age_s: float = ROBOT_STATE_AGE_S, sample_lead_s: float = 0.0,
             transit_s: tuple[float, float] = (0.0, 0.0)) -> SimResult:
    """Run the loop. ``skip_idle_ticks=False`` steps every tick one by one (the slow,
    obvious way; the tests check that skipping gives the same trace).

    What the lab's hosts add, for a lab run's twin (``labrun.twin_timing``; by default
    half a tick of state age and nothing else: the loop as the model alone makes it):
    - ``robot_state_age_s``: how old the state the plant samples is, 0 to one robot tick;
    - ``sample_lead_s``: the plant samples this long before each state-period mark of the
      motion's time (0 to one state period; the lab's plant node: one to two ticks);
    - ``transit_s``: (forward, backward) added to every packet's delay in that direction:
      the hosts' stacks, and forward also the controller's own time to answer (the sim's
      answers at once)."""
    if not 0.0 <= robot_state_age_s <= settings.robot_period_s:
        raise ValueError(f"robot_state_age_s must be within 0..{settings.robot_period_s:g} s "
                         f"(one robot tick), got {robot_state_age_s!r}")
    period_s = settings.ticks_per_state * settings.robot_period_s
    if not 0.0 <= sample_lead_s < period_s:
        raise ValueError(f"sample_lead_s must be within 0..{period_s:g} s (one state period), "
                         f"got {sample_lead_s!r}")
    if len(transit_s) != 2 or not all(0.0 <= x < 1.0 for x in transit_s):
        raise ValueError(f"transit_s must be (forward, backward) in 0..1 s, got {transit_s!r}")
    rng = random.Random(seed)
    key = rng.randbytes(32)
    tick_ns = round(settings.robot_period_s * 1e9)
    # The state the plant reads lies this far from the robot's current tick toward its last.
    lag = robot_state_age_s / settings.robot_period_s
    t_start_ns = -round(warmup_s * 1e9)
    # The motion's time zero: the samples (on the ticks of every state period from 0)
    # fall sample_lead_s before its marks.
    t0_ns = round(sample_lead_s * 1e9)
    n_ticks = round((t0_ns + duration_s * 1e9 - t_start_ns) / tick_ns) + 1
    now = [t_start_ns]

    def clock() -> int:
        return now[0]

    age = max_age_ns(profile)
    ctl = ControllerCore(
        settings, controller or make_controller(settings), reference,
        wire.Encoder(key, session=rng.getrandbits(63)),
        wire.Decoder(key, max_age_ns=age, max_future_ns=age),
        t0_ns=t0_ns, clock_ns=clock, own_time=True)
    plant = PlantCore(settings, wire.Encoder(key, session=rng.getrandbits(63)),
                      wire.Decoder(key, max_age_ns=age, max_future_ns=age))
    robot = SimulatedRobot()
    # Queue limits as the lab's engines size them (a profile that sets none).
    pps = peak_pps(profile)
    forward, backward = resolve_limits(profile.forward, profile.backward, pps)
    channels = {"forward": Channel(forward, seed=rng.getrandbits(32)),
                "backward": Channel(backward, seed=rng.getrandbits(32))}
    run_clock = RunClock.for_loop(seed, t0_ns, settings)
    for name, ch in channels.items():
        ch.pair(seed, name)
        ch.record_fates()
        ch.start_trace(t0_ns / 1e9)
    transit_ns = {"forward": round(transit_s[0] * 1e9), "backward": round(transit_s[1] * 1e9)}
    schedule = [(t0_ns + round(st.at_s * 1e9), st) for st in profile.schedule]
    in_flight: list[_InFlight] = []
    order = 0
    background = background_packets(profile, t_start_ns, t_start_ns + n_ticks * tick_ns, seed=seed)
    next_bg = {"forward": 0, "backward": 0}

    def send(direction: str, data: bytes, at_ns: int) -> None:
        nonlocal order
        bg, i = background[direction], next_bg[direction]
        while i < len(bg) and bg[i][0] <= at_ns:
            channels[direction].offer(bg[i][0] / 1e9, bg[i][1])
            i += 1
        next_bg[direction] = i
        head = wire.peek_header(data)
        key = run_clock.key(head[0], head[2]) if head is not None else None
        for d in channels[direction].offer(at_ns / 1e9, len(data) + UDP_OVERHEAD_BYTES, key):
            payload = _flip_bit(data, rng) if d.corrupted else data
            order += 1
            release_ns = max(at_ns, round(d.release_s * 1e9)) + transit_ns[direction]
            heapq.heappush(in_flight, _InFlight(release_ns, order, direction, payload))

    first_trace = -(-(t0_ns - t_start_ns) // tick_ns)  # the first tick at or after t0
    n_trace = n_ticks - first_trace
    t_arr = np.empty(n_trace)
    q_arr = np.empty((n_trace, 6))
    qd_arr = np.empty((n_trace, 6))
    u_arr = np.empty((n_trace, 6))
    stopped_arr = np.empty(n_trace, dtype=bool)
    age_arr = np.empty(n_trace)
    every = settings.ticks_per_state
    dt_tick = settings.robot_period_s
    stop_accel = settings.stop_accel_rad_s2
    commander = SpeedCommander()
    before = robot.read_state()  # the robot's state at the tick before this one

    # A controller node that ended (a plug-in hung for good) answers nothing more, as in
    # the lab: the plant's watchdog stops the robot.
    controller_error: str | None = None
    k = 0
    while k < n_ticks:
        t = t_start_ns + k * tick_ns
        while schedule and schedule[0][0] <= t:
            _, st = schedule.pop(0)
            step_forward, step_backward = resolve_limits(st.forward, st.backward, pps)
            channels["forward"].reconfigure(step_forward)
            channels["backward"].reconfigure(step_backward)
        while in_flight and in_flight[0].release_ns <= t:
            p = heapq.heappop(in_flight)
            now[0] = p.release_ns
            if p.direction == "forward":
                plant.on_datagram(p.data, p.release_ns)
            elif controller_error is None:
                try:
                    ctl.on_datagram(p.data, p.release_ns,
                                    send=lambda out, at=p.release_ns: send("forward", out, at))
                except PluginHungError as e:
                    controller_error = str(e)
        now[0] = t
        state = robot.read_state()
        cmd = plant.command(t)
        if k % every == 0:
            send("backward", plant.state_datagram(t, t, _aged(state, before, lag, dt_tick)), t)
        # The command holds until the next thing that can change it: a packet's
        # arrival, the next state sample, a schedule step, the plant's own deadline.
        horizon_ns = [t_start_ns + (k // every + 1) * every * tick_ns]
        if in_flight:
            horizon_ns.append(in_flight[0].release_ns)
        if schedule:
            horizon_ns.append(schedule[0][0])
        held = plant.holds_until_ns()
        if held is not None:
            horizon_ns.append(held)
        next_k = min(n_ticks, max(k + 1, -(-(min(horizon_ns) - t_start_ns) // tick_ns)))
        if not skip_idle_ticks:
            next_k = k + 1
        n = next_k - k
        lo, hi = k - first_trace, next_k - first_trace
        batch = None
        if not cmd.stop:
            commander.tick(state.qd_rad_s, cmd.u_rad_s2, dt_tick)  # (re)syncs with the robot
            batch = robot.accelerate(cmd.u_rad_s2, n, dt_tick)
        if batch is not None:
            q_ticks, qd_ticks = batch
            commander.advance(cmd.u_rad_s2, n, dt_tick)
        else:
            q_ticks, qd_ticks = np.empty((n, 6)), np.empty((n, 6))
            for i in range(n):
                st_i = robot.read_state() if i else state
                q_ticks[i], qd_ticks[i] = st_i.q_rad, st_i.qd_rad_s
                if cmd.stop:
                    commander.reset()
                    robot.stop(stop_accel)
                else:
                    qd_target, a = (commander.revise(cmd.u_rad_s2, dt_tick) if i == 0 else
                                    commander.tick(st_i.qd_rad_s, cmd.u_rad_s2, dt_tick))
                    robot.command_speed(qd_target, a, dt_tick)
                robot.advance(dt_tick)
        before = JointState(state.robot_time_s + (n - 1) * dt_tick, q_ticks[-1], qd_ticks[-1])
        if hi > 0:
            a0 = max(lo, 0)
            sl = slice(a0 - lo, n)
            ts = t_start_ns + np.arange(k + (a0 - lo), next_k) * tick_ns
            t_arr[a0:hi] = (ts - t0_ns) / 1e9
            q_arr[a0:hi] = q_ticks[sl]
            qd_arr[a0:hi] = qd_ticks[sl]
            u_arr[a0:hi] = 0.0 if cmd.stop else cmd.u_rad_s2
            stopped_arr[a0:hi] = cmd.stop
            age_arr[a0:hi] = np.nan if cmd.stop else (ts - cmd.based_on_ns) / 1e9
        k = next_k

    ref = reference.evaluate(t_arr)
    trace = Trace(t_s=t_arr, q_rad=q_arr, qd_rad_s=qd_arr, q_ref_rad=ref[:, :, 0],
                  qd_ref_rad_s=ref[:, :, 1], u_rad_s2=u_arr, stopped=stopped_arr,
                  control_age_s=age_arr)
    counters = {
        "channel_forward": channels["forward"].counters(),
        "channel_backward": channels["backward"].counters(),
        "controller_rejected": dict(ctl.decoder.counts),
        "plant_rejected": dict(plant.decoder.counts),
        "controller_buffer": dict(ctl.buffer.counts),
        "plant_buffer": dict(plant.buffer.counts),
        "watchdog_trips": plant.watchdog_trips,
        "controller_fallbacks": dict(ctl.fallback_counts),
        "robot_limit_hits": robot.physics.limit_hits,
    }
    guard = ctl.guard_report()
    if guard is not None:
        counters["controller_guard"] = guard
    ctl.close()
    return SimResult(trace=trace, controller_columns=ctl.log.columns() if ctl.log else {},
                     counters=counters, status_counts=dict(ctl.status_counts),
                     clock=ctl.clock_report(), error=controller_error,
                     fates={name: list(ch.fates or ()) for name, ch in channels.items()})
