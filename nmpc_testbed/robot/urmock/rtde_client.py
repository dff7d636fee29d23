"""A minimal RTDE client that sees every package: for tests, benchmarks and diagnosis.

ur-rtde keeps only the newest package; this client keeps them all, so a benchmark can
check the controller clock of every package and a test can speak the protocol wrongly
on purpose. Blocking, one thread, protocol version 2.
"""

from __future__ import annotations

import socket
import struct
import time
from collections.abc import Sequence
from typing import Any

from nmpc_testbed.robot.urmock.wire import (
    HEADER,
    HEADER_SIZE,
    FrameReader,
    InputRecipe,
    OutputRecipe,
    PackageType,
    Setup,
    encode,
)


class RtdeProtocolError(RuntimeError):
    """The controller answered something the protocol does not allow here."""


class RtdeClient:
    def __init__(self, address: str, port: int = 30004, timeout_s: float = 3.0) -> None:
        self.sock = socket.create_connection((address, port), timeout=timeout_s)
        self.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self.timeout_s = timeout_s
        self._reader = FrameReader()
        self._outputs: dict[int, OutputRecipe] = {}
        self.data: list[tuple[int, bytes]] = []  # data packages that arrived during requests

    def close(self) -> None:
        self.sock.close()

    def __enter__(self) -> RtdeClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # --- raw
    def send_raw(self, data: bytes) -> None:
        self.sock.sendall(data)

    def next_package(self, timeout_s: float | None = None) -> tuple[int, bytes]:
        deadline = time.monotonic() + (self.timeout_s if timeout_s is None else timeout_s)
        while True:
            frame = self._reader.next()
            if frame is not None:
                return frame
            left = deadline - time.monotonic()
            if left <= 0:
                raise TimeoutError("no RTDE package from the controller in time")
            self.sock.settimeout(left)
            chunk = self.sock.recv(65536)
            if not chunk:
                raise ConnectionError("the controller closed the connection")
            self._reader.feed(chunk)

    def request(self, package_type: int, payload: bytes = b"") -> bytes:
        """Send one request and return the payload of its reply (data packages that come
        in between are kept in ``self.data``)."""
        self.send_raw(encode(package_type, payload))
        while True:
            t, body = self.next_package()
            if t == package_type:
                return body
            if t == PackageType.DATA_PACKAGE:
                self.data.append((t, body))
                continue
            raise RtdeProtocolError(f"asked {chr(package_type)!r}, got {chr(t)!r}")

    # --- protocol
    def negotiate(self, version: int = 2) -> bool:
        return self.request(PackageType.REQUEST_PROTOCOL_VERSION, struct.pack(">H", version)) == b"\x01"

    def controller_version(self) -> tuple[int, int, int, int]:
        return struct.unpack(">IIII", self.request(PackageType.GET_URCONTROL_VERSION))

    def setup_outputs(self, names: Sequence[str], frequency_hz: float = 500.0) -> OutputRecipe:
        body = self.request(PackageType.SETUP_OUTPUTS,
                            struct.pack(">d", frequency_hz) + ",".join(names).encode())
        setup = Setup(tuple(names), tuple(body[1:].decode().split(",")) if len(body) > 1 else ())
        if body[0] == 0 or not setup.ok:
            raise RtdeProtocolError(f"output setup refused: {body[1:].decode()!r}")
        recipe = OutputRecipe.build(body[0], setup, 1)
        self._outputs[recipe.recipe_id] = recipe
        return recipe

    def setup_inputs(self, names: Sequence[str]) -> InputRecipe:
        body = self.request(PackageType.SETUP_INPUTS, ",".join(names).encode())
        setup = Setup(tuple(names), tuple(body[1:].decode().split(",")) if len(body) > 1 else ())
        if body[0] == 0 or not setup.ok:
            raise RtdeProtocolError(f"input setup refused: {body[1:].decode()!r}")
        return InputRecipe.build(body[0], setup)

    def start(self) -> bool:
        return self.request(PackageType.START) == b"\x01"

    def pause(self) -> bool:
        return self.request(PackageType.PAUSE) == b"\x01"

    def send_input(self, recipe: InputRecipe, values: Sequence[Any]) -> None:
        self.send_raw(recipe.encode(values))

    def receive(self, timeout_s: float | None = None) -> dict[str, Any]:
        """The next data package, decoded by its output recipe."""
        if self.data:
            _, body = self.data.pop(0)
        else:
            while True:
                t, body = self.next_package(timeout_s)
                if t == PackageType.DATA_PACKAGE:
                    break
        recipe = self._outputs[body[0]]
        return recipe.decode(body[1:])


def frame(package_type: int, payload: bytes) -> bytes:
    """A package with a correct header (for tests that send odd payloads)."""
    return HEADER.pack(HEADER_SIZE + len(payload), package_type) + payload
