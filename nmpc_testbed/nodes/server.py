"""The controller node on a real UDP socket (lab, or a real rig by hand: ``serve``).

Event-driven: it sleeps in ``select`` until a datagram arrives, hands it to
``ControllerCore`` and sends the control back to the address the newest state came
from. Datagrams are read whole (up to 64 KiB) so oversized ones are seen and counted,
never silently truncated into something that parses. A flood only costs the decode of
each datagram; nothing in the loop blocks. With a ``Rehearsal`` (``nodes/rehearsal.py``)
it also wakes shortly before each state packet is due, to warm the packet path.
"""

from __future__ import annotations

import select
import socket
import time
from collections.abc import Callable

from nmpc_testbed.nodes.controller import ControllerCore
from nmpc_testbed.nodes.rehearsal import Rehearsal

RECV_BYTES = 65536


def bind_udp(address: str, port: int) -> socket.socket:
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
    sock.bind((address, port))
    sock.setblocking(False)
    return sock


def serve(core: ControllerCore, sock: socket.socket, *,
          until_ns: Callable[[], int | None] = lambda: None,
          should_stop: Callable[[], bool] = lambda: False,
          clock_ns: Callable[[], int] = time.time_ns, rehearsal: Rehearsal | None = None) -> dict:
    """Run until ``until_ns()`` (clock_ns time; None: not known yet) or ``should_stop()``;
    return counters."""
    sent = send_errors = 0
    while not should_stop():
        until = until_ns()
        if until is not None and clock_ns() >= until:
            break
        timeout_s = 0.1
        if rehearsal is not None:
            mono = time.monotonic_ns()
            if rehearsal.run_if_due(mono):
                continue
            wait = rehearsal.wait_s(mono)
            if wait is not None:
                timeout_s = min(timeout_s, wait)
        # select, not poll: poll waits whole milliseconds, and a rehearsal a millisecond
        # late would meet the packet.
        if not select.select([sock], [], [], timeout_s)[0]:
            continue
        # Drain everything queued: only the newest state matters, but each is counted.
        while True:
            try:
                data, peer = sock.recvfrom(RECV_BYTES)
            except BlockingIOError:
                break
            except OSError:
                break
            arrived = time.monotonic_ns()
            def send(reply: bytes, peer=peer) -> None:
                nonlocal sent, send_errors
                try:
                    sock.sendto(reply, peer)
                    sent += 1
                except OSError:
                    send_errors += 1

            if core.on_datagram(data, clock_ns(), peer, send=send) is not None and rehearsal is not None:
                rehearsal.arrived(data, arrived)
    return {"sent": sent, "send_errors": send_errors}
