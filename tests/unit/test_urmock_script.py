"""The emulated control script on the mock's joints: the register protocol, cycle by cycle.

These drive ``UrController`` directly (no sockets), writing registers the way ur-rtde's
input recipes do, and reading the answers the way its output recipe does.
"""

from __future__ import annotations

import numpy as np
import pytest

from nmpc_testbed.control.model import propagate
from nmpc_testbed.robot.base import speed_command_for_acceleration
from nmpc_testbed.robot.urmock.controller import (
    STATUS_PROGRAM_RUNNING,
    RuntimeState,
    UrController,
)
from nmpc_testbed.robot.urmock.script import SIGNAL_DONE, SIGNAL_READY, parse_program
from nmpc_testbed.robot.urmock.wire import resolve_inputs

DT = 0.002


def control_script(offset: int = 0) -> str:
    """The parts of ur-rtde's uploaded script the mock reads (same shape as on the wire)."""
    return (
        "def rtde_control():\n# HEADER_BEGIN\n"
        "    global reg_offset_float = # float register offset\n"
        f"{offset}    global reg_offset_int = # int register offset\n"
        f"{offset}    global force_mode_type = 2\n"
        '    textmsg("RTDE Control Script Loaded")\n'
        "# NODE_CONTROL_LOOP_ENDS\nend\n"
    )


class Client:
    """Writes input registers like ur-rtde's recipes (command id + doubles + ints)."""

    def __init__(self, ctrl: UrController, offset: int = 0) -> None:
        self.ctrl = ctrl
        self.o = offset

    def send(self, cmd: int, doubles: tuple[float, ...] = (), ints: tuple[int, ...] = ()) -> None:
        o = self.o
        names = ([f"input_int_register_{o}"] + [f"input_double_register_{o + i}"
                                                for i in range(len(doubles))]
                 + [f"input_int_register_{o + 1 + i}" for i in range(len(ints))])
        setup = resolve_inputs(names)
        self.ctrl.input_writer(setup.names, setup.types)((cmd, *doubles, *ints))

    @property
    def answer(self) -> int:
        return self.ctrl.registers.output_int[self.o]

    def call(self, cmd: int, doubles: tuple[float, ...] = (), ints: tuple[int, ...] = (),
             max_ticks: int = 5000) -> int:
        """A non-realtime command as ur-rtde does it: send, wait for 2, send 0, wait for 1.
        Returns the ticks until done."""
        self.send(cmd, doubles, ints)
        ticks = 0
        while self.answer != SIGNAL_DONE or ticks == 0:
            assert ticks < max_ticks, f"command {cmd} not done after {max_ticks} ticks"
            self.ctrl.tick()
            ticks += 1
        self.send(0)
        self.ctrl.tick()
        assert self.answer == SIGNAL_READY
        return ticks


def started(offset: int = 0, q0=None) -> tuple[UrController, Client]:
    ctrl = UrController(q0)
    program = parse_program(control_script(offset))
    assert program is not None and program.is_rtde_control and program.int_offset == offset
    ctrl.start_program(program)
    ctrl.tick()
    return ctrl, Client(ctrl, offset)


def run(ctrl: UrController, ticks: int) -> None:
    for _ in range(ticks):
        ctrl.tick()


def test_program_start_signals_ready_and_playing():
    ctrl, client = started()
    assert ctrl.runtime_state == RuntimeState.PLAYING
    assert client.answer == SIGNAL_READY
    status = ctrl.getter("robot_status_bits")()[0]
    assert status & STATUS_PROGRAM_RUNNING
    # async progress word: bit 15 clear = no async operation running
    assert ctrl.registers.output_int[2] & 0x8000 == 0


def test_clock_advances_exactly_one_period_per_tick():
    ctrl = UrController()
    stamps = []
    for _ in range(1000):
        ctrl.tick()
        stamps.append(ctrl.getter("timestamp")()[0])
    assert np.all(np.diff(stamps) == pytest.approx(DT, abs=1e-12))
    assert stamps[-1] == pytest.approx(1000 * DT, abs=1e-12)


def test_speedj_accelerates_at_a_to_the_target_and_motion_persists():
    ctrl, client = started()
    target = np.array([0.5, -0.25, 0.1, 0.0, 0.2, -0.5])
    client.send(9, (*target, 2.0, DT))
    run(ctrl, 10)  # 20 ms at 2 rad/s^2 on the leading joint: 0.04 rad/s
    np.testing.assert_allclose(ctrl.physics.qd_rad_s, target / 0.5 * 0.04, atol=1e-12)
    run(ctrl, 200)
    np.testing.assert_allclose(ctrl.physics.qd_rad_s, target, atol=1e-12)
    client.send(0)  # the register returns to 0: a real UR keeps the last speed
    run(ctrl, 100)
    np.testing.assert_allclose(ctrl.physics.qd_rad_s, target, atol=1e-12)
    assert client.answer == SIGNAL_READY


def test_acceleration_commands_reproduce_the_double_integrator_exactly():
    """speedJ(qd + u dt, a = max|u|, dt) each tick is the paper's plant, exactly."""
    rng = np.random.default_rng(1)
    q0 = rng.uniform(-1, 1, 6)
    ctrl, client = started(q0=q0)
    q, qd = q0.copy(), np.zeros(6)
    for _ in range(300):
        u = rng.uniform(-4, 4, 6)
        qd_target, a = speed_command_for_acceleration(ctrl.physics.qd_rad_s, u, DT)
        client.send(9, (*qd_target, a, DT))
        ctrl.tick()
        q, qd = propagate(q, qd, u, DT)
    np.testing.assert_allclose(ctrl.physics.q_rad, q, atol=1e-9)
    np.testing.assert_allclose(ctrl.physics.qd_rad_s, qd, atol=1e-9)


def test_speedstop_is_done_only_when_the_joints_stand_still():
    ctrl, client = started()
    client.send(9, (1.0,) * 6 + (10.0, DT))
    run(ctrl, 100)
    ticks = client.call(15, (5.0,))
    # 1 rad/s at 5 rad/s^2 takes 0.2 s = 100 ticks
    assert 99 <= ticks <= 101
    assert np.all(ctrl.physics.qd_rad_s == 0.0)


def test_servoj_follows_a_position_target_and_servostop_stops():
    ctrl, client = started()
    target = np.full(6, 0.1)
    for _ in range(300):
        client.send(11, (*target, 0.5, 0.5, DT, 0.1, 300.0))
        ctrl.tick()
    np.testing.assert_allclose(ctrl.physics.q_rad, target, atol=1e-4)
    client.call(16, (2.0,))
    assert np.all(ctrl.physics.qd_rad_s == 0.0)


def test_movej_blocks_until_the_target_is_reached():
    ctrl, client = started()
    target = (0.3, -0.2, 0.1, 0.0, 0.5, -0.4)
    ticks = client.call(1, (*target, 1.0, 1.4), ints=(0,))
    np.testing.assert_allclose(ctrl.physics.q_rad, target, atol=1e-4)
    assert np.all(np.abs(ctrl.physics.qd_rad_s) < 1e-3)
    assert ticks * DT > 0.5  # 0.5 rad at <= 1 rad/s cannot be quicker


def test_async_movej_reports_progress_and_finishes():
    ctrl, client = started()
    client.call(1, (0.2,) * 6 + (1.0, 1.4), ints=(1,))  # answered at once
    word = ctrl.registers.output_int[2]
    assert word & 0x8000  # running
    run(ctrl, 2000)
    word = ctrl.registers.output_int[2]
    assert word & 0x8000 == 0  # finished
    np.testing.assert_allclose(ctrl.physics.q_rad, 0.2, atol=1e-4)


def test_watchdog_stops_the_program_when_the_register_is_not_written():
    ctrl, client = started()
    client.call(35, (10.0,))  # 10 Hz: 50 ticks
    client.send(9, (1.0,) * 6 + (40.0, DT))
    for _ in range(200):  # keep writing (as kickWatchdog / speedJ do): stays alive
        client.send(9, (1.0,) * 6 + (40.0, DT))
        ctrl.tick()
    assert ctrl.program_running
    run(ctrl, 50)
    assert ctrl.program_running
    run(ctrl, 2)
    assert not ctrl.program_running
    assert ctrl.last_end == "watchdog"
    run(ctrl, 100)  # a program stop brakes the joints
    assert np.all(ctrl.physics.qd_rad_s == 0.0)


def test_stopscript_ends_the_program_and_stops_the_joints():
    ctrl, client = started()
    client.send(9, (0.5,) * 6 + (5.0, DT))
    run(ctrl, 100)
    client.send(255)
    ctrl.tick()
    assert ctrl.runtime_state == RuntimeState.STOPPED
    assert not ctrl.getter("robot_status_bits")()[0] & STATUS_PROGRAM_RUNNING
    run(ctrl, 100)
    assert np.all(ctrl.physics.qd_rad_s == 0.0)
    # stopped: commands are no longer executed
    client.send(9, (0.5,) * 6 + (5.0, DT))
    run(ctrl, 10)
    assert np.all(ctrl.physics.qd_rad_s == 0.0)


def test_upper_range_registers_use_offset_24():
    ctrl, client = started(offset=24)
    assert ctrl.registers.output_int[24] == SIGNAL_READY
    assert ctrl.registers.output_int[0] == 0
    client.send(9, (0.3,) * 6 + (10.0, DT))
    run(ctrl, 100)
    np.testing.assert_allclose(ctrl.physics.qd_rad_s, 0.3, atol=1e-12)
    client.call(35, (10.0,))
    assert ctrl.script.watchdog.variable == "input_int_register_24"


def test_an_unmodelled_command_is_still_answered_and_counted():
    seen = []
    ctrl = UrController(on_unsupported=seen.append)
    ctrl.start_program(parse_program(control_script()))
    ctrl.tick()
    client = Client(ctrl)
    client.call(3, (0.1,) * 6 + (0.2, 0.2), ints=(0,))  # moveL: not modelled
    assert ctrl.unsupported["movel"] == 1
    assert seen == [3]
    assert np.all(ctrl.physics.q_rad == 0.0)
    client.call(200)  # an id the script does not know
    assert ctrl.unsupported["cmd_200"] == 1


@pytest.mark.parametrize("doubles, why", [
    ((7.0,) * 6 + (1.0, 1.0), "outside the joint range"),
    ((0.1,) * 6 + (0.0, 1.0), "must be > 0"),
    ((0.1,) * 6 + (1.0, float("nan")), "must be > 0"),
])
def test_an_impossible_movej_ends_the_program_instead_of_hanging(doubles, why):
    ctrl, client = started()
    client.send(1, doubles, ints=(0,))
    ctrl.tick()
    assert not ctrl.program_running
    assert why in ctrl.last_end


def test_a_second_program_replaces_the_first():
    ctrl, _ = started()
    ctrl.start_program(parse_program(control_script(24)))
    assert ctrl.program_ends["replaced by a new program"] == 1
    ctrl.tick()
    assert ctrl.registers.output_int[24] == SIGNAL_READY


def test_a_program_that_is_not_the_control_script_ends_at_once():
    ctrl = UrController()
    program = parse_program('def my_prog():\n  movej([0,0,0,0,0,0])\nend\n')
    assert program is not None and not program.is_rtde_control
    ctrl.start_program(program)
    ctrl.tick()
    assert ctrl.runtime_state == RuntimeState.STOPPED


@pytest.mark.parametrize("text", ["", "movej([0,0,0,0,0,0])\n", "\x00\xff garbage", "def (:\nend\n"])
def test_text_that_is_not_a_program_is_not_parsed(text):
    assert parse_program(text) is None


def test_payload_and_tcp_settings_outlive_the_program():
    ctrl, client = started()
    client.call(17, (1.5, 0.0, 0.0, 0.1))
    client.call(29, (0.0, 0.0, 0.12, 0.0, 0.0, 0.0))
    client.send(255)
    ctrl.tick()
    assert ctrl.getter("payload")() == (1.5,)
    assert ctrl.getter("payload_cog")() == (0.0, 0.0, 0.1)
    assert ctrl.tool.tcp_offset[2] == 0.12


def test_every_known_output_variable_packs_into_its_recipe():
    from nmpc_testbed.robot.urmock.variables import INPUT_TYPES, OUTPUT_TYPES
    from nmpc_testbed.robot.urmock.wire import OutputRecipe, resolve_outputs

    names = sorted(OUTPUT_TYPES) + sorted(INPUT_TYPES) + [
        "input_int_register_3", "input_double_register_30", "input_bit_register_100",
        "output_int_register_47", "output_double_register_0", "output_bit_register_64"]
    ctrl, client = started()
    client.send(9, (0.1,) * 6 + (1.0, DT))
    ctrl.tick()
    recipe = OutputRecipe.build(1, resolve_outputs(names), 1)
    decoded = recipe.decode(recipe.layout.pack(*ctrl.packer(recipe.names)()))
    assert decoded["timestamp"] == pytest.approx(2 * DT)
    assert decoded["actual_qd"] == pytest.approx((0.002,) * 6)
    assert decoded["runtime_state"] == RuntimeState.PLAYING
    assert decoded["joint_mode"] == (253,) * 6
    assert decoded["input_int_register_3"] == 0
