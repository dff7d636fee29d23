"""The dashboard server (port 29999): newline-terminated text commands and answers.

Answers follow a real e-Series controller for what ur-rtde and an operator ask
(``PolyscopeVersion``, ``get serial number``, ``is in remote control``, ``stop``, ``play``,
``robotmode``, ``programState``, ``running``, ``safetystatus``, ``quit``, ...); anything else
gets the controller's ``could not understand`` line. One extra command, ``urmock stats``,
answers the mock's statistics as one line of JSON.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from nmpc_testbed.robot.urmock.controller import RuntimeState, UrController

GREETING = "Connected: Universal Robots Dashboard Server\n"
SERIAL_NUMBER = "20235500001"
MAX_LINE_BYTES = 4096


@dataclass(frozen=True, slots=True)
class Answer:
    text: str
    close: bool = False


def answer(line: str, controller: UrController, stats_json: Callable[[], str]) -> Answer:
    """The dashboard's answer to one command line (without its newline)."""
    command = line.strip()
    key = command.lower()
    version = str(controller.version)
    program = controller.program
    name = f"{program.name}.urp" if program else "<unnamed>"
    fixed = {
        "polyscopeversion": f"URSoftware {version} (urmock)",
        "version": version,
        "get serial number": SERIAL_NUMBER,
        "get robot model": "UR5",
        "is in remote control": "true",
        "robotmode": "Robotmode: RUNNING",
        "safetymode": "Safetymode: NORMAL",
        "safetystatus": "Safetystatus: NORMAL",
        "running": f"Program running: {'true' if controller.program_running else 'false'}",
        "get loaded program": f"Loaded program: {name}" if program else "No program loaded",
        "isprogramsaved": f"true {name}",
        "power on": "Powering on",
        "power off": "Powering off",
        "brake release": "Brake releasing",
        "close popup": "closing popup",
        "close safety popup": "closing safety popup",
        "unlock protective stop": "Protective stop releasing",
        "clear operational mode": "No longer controlling the operational mode. "
                                  "Current operational mode: 'AUTOMATIC'.",
        "get operational mode": "NONE",
    }
    if key in fixed:
        return Answer(fixed[key])
    if key == "programstate":
        state = "PLAYING" if controller.program_running else "STOPPED"
        return Answer(f"{state} {name}")
    if key == "stop":
        # ur-rtde sends this after stopScript, when the program has already ended.
        controller.stop_program("dashboard stop")
        return Answer("Stopped")
    if key == "play":
        if controller.play():
            return Answer("Starting program")
        return Answer("Failed to execute: play")
    if key == "pause":
        if controller.runtime_state != RuntimeState.PLAYING:
            return Answer("Failed to execute: pause")
        # The mock has no paused program state: a pause ends the program like a stop.
        controller.stop_program("dashboard pause")
        return Answer("Pausing program")
    if key == "quit":
        return Answer("Disconnected", close=True)
    if key == "urmock stats":
        return Answer(stats_json())
    return Answer(f"could not understand: '{command}'")
