"""Network namespaces: create, remove, look inside, and run code or commands in them.

Named namespaces are the iproute2 kind (a bind mount under /run/netns), made and
removed with pyroute2, so ``ip netns`` sees them too. Three ways to run something in
a namespace:

- ``run_in_netns(netns, argv)``: a command, as ``ip netns exec`` runs it (its own view
  of /sys as well), returned as a ``subprocess.Popen``;
- ``call_in_netns(netns, fn, *args)``: a Python function in a forked child, for the
  few things only a process inside can do (its sysctls); the result comes back;
- ``call_in_scratch_netns(fn, *args)``: the same in a brand-new, unnamed namespace that
  dies with the child, for probes that must leave nothing behind even when killed.
"""

from __future__ import annotations

import ctypes
import errno
import os
import pickle
import signal
import subprocess
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, TypeVar

NETNS_DIR = Path("/run/netns")
CLONE_NEWNS = 0x00020000
CLONE_NEWNET = 0x40000000
_MS_REC = 0x4000
_MS_SLAVE = 1 << 19
_MNT_DETACH = 2

T = TypeVar("T")


def _libc() -> ctypes.CDLL:
    return ctypes.CDLL(None, use_errno=True)


def netns_path(name: str) -> Path:
    return NETNS_DIR / name


def netns_exists(name: str) -> bool:
    return netns_path(name).exists()


def list_netns() -> list[str]:
    try:
        return sorted(p.name for p in NETNS_DIR.iterdir())
    except FileNotFoundError:
        return []


def create_netns(name: str) -> None:
    """Create a named namespace; FileExistsError if the name is taken."""
    from pyroute2 import netns

    if netns_exists(name):
        raise FileExistsError(errno.EEXIST, "network namespace exists", name)
    netns.create(name)


def remove_netns(name: str) -> bool:
    """Remove a named namespace; False if it was already gone.

    Processes still inside keep the namespace's network alive after this (the name
    is gone, the interfaces are not): ``pids_in_netns`` finds them first.
    """
    path = netns_path(name)
    if not path.exists():
        return False
    libc = _libc()
    # Not mounted (half-made by a killed process) is fine: then only the file is left.
    libc.umount2(str(path).encode(), _MNT_DETACH)
    try:
        path.unlink()
    except FileNotFoundError:
        return False
    return True


def netns_inode(name: str) -> int | None:
    """The namespace's identity (inode of its nsfs file), or None if not mounted."""
    try:
        st = os.stat(netns_path(name))
    except FileNotFoundError:
        return None
    # An unmounted placeholder is a plain file on the tmpfs, not an nsfs inode.
    own = os.stat(NETNS_DIR)
    return st.st_ino if st.st_dev != own.st_dev else None


def current_netns_name() -> str | None:
    """The name under /run/netns of the namespace this process is in, or None."""
    me = os.stat("/proc/self/ns/net")
    init = _stat_or_none("/proc/1/ns/net")
    if init is not None and (init.st_dev, init.st_ino) == (me.st_dev, me.st_ino):
        return None
    for name in list_netns():
        st = _stat_or_none(str(netns_path(name)))
        if st is not None and (st.st_dev, st.st_ino) == (me.st_dev, me.st_ino):
            return name
    return None


def _stat_or_none(path: str) -> os.stat_result | None:
    try:
        return os.stat(path)
    except OSError:
        return None


def pids_in_netns(name: str) -> list[int]:
    """Processes whose network namespace is the named one."""
    target = _stat_or_none(str(netns_path(name)))
    if target is None:
        return []
    pids = []
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        st = _stat_or_none(f"/proc/{entry}/ns/net")
        if st is not None and (st.st_dev, st.st_ino) == (target.st_dev, target.st_ino):
            pids.append(int(entry))
    return sorted(pids)


# --------------------------------------------------------------------------- commands


class _Enter:
    """The child side of ``run_in_netns``: enter the namespace like ``ip netns exec``.

    Runs between fork and exec, so it only makes system calls on what the parent
    prepared (an open namespace fd, the libc handle).
    """

    def __init__(self, fd: int, libc: ctypes.CDLL) -> None:
        self.fd, self.libc = fd, libc

    def __call__(self) -> None:
        if self.libc.setns(self.fd, CLONE_NEWNET) != 0:
            raise OSError(ctypes.get_errno(), "setns failed")
        # A private mount namespace with a fresh /sys, so /sys/class/net shows this
        # namespace's interfaces. Not essential: without it only /sys is the host's.
        if self.libc.unshare(CLONE_NEWNS) == 0:
            self.libc.mount(b"none", b"/", None, _MS_REC | _MS_SLAVE, None)
            self.libc.umount2(b"/sys", _MNT_DETACH)
            self.libc.mount(b"sysfs", b"/sys", b"sysfs", 0, None)


def run_in_netns(netns: str, argv: Sequence[str], **popen_kwargs: Any) -> subprocess.Popen:
    """Start ``argv`` inside the named namespace; keyword arguments go to Popen.

    FileNotFoundError if the namespace does not exist (or the program is missing).
    """
    path = netns_path(netns)
    fd = os.open(path, os.O_RDONLY | os.O_CLOEXEC)
    try:
        pass_fds = tuple(popen_kwargs.pop("pass_fds", ())) + (fd,)
        return subprocess.Popen(list(argv), preexec_fn=_Enter(fd, _libc()),
                                pass_fds=pass_fds, **popen_kwargs)
    finally:
        os.close(fd)


# --------------------------------------------------------------------------- functions


def _fork_call(enter: Callable[[], None], fn: Callable[..., T], args: tuple) -> T:
    read_fd, write_fd = os.pipe()
    pid = os.fork()
    if pid == 0:  # child: never returns
        code = 0
        try:
            os.close(read_fd)
            enter()
            outcome: tuple[bool, Any] = (True, fn(*args))
        except BaseException as e:  # noqa: BLE001 - everything goes back to the parent
            outcome = (False, e)
        try:
            data = pickle.dumps(outcome)
        except Exception as e:  # an unpicklable result or exception
            data = pickle.dumps((False, RuntimeError(f"{type(e).__name__}: {e}")))
        try:
            with os.fdopen(write_fd, "wb") as f:
                f.write(data)
        except BaseException:
            code = 1
        os._exit(code)
    os.close(write_fd)
    try:
        with os.fdopen(read_fd, "rb") as f:
            data = f.read()
    finally:
        _, status = os.waitpid(pid, 0)
    if not data:
        sig = os.WTERMSIG(status) if os.WIFSIGNALED(status) else None
        raise ChildProcessError(f"namespace helper died ({signal.Signals(sig).name if sig else status})")
    ok, value = pickle.loads(data)
    if ok:
        return value
    raise value


def call_in_netns(netns: str, fn: Callable[..., T], *args: Any) -> T:
    """``fn(*args)`` in a forked child inside the named namespace; its result or error."""
    fd = os.open(netns_path(netns), os.O_RDONLY | os.O_CLOEXEC)
    libc = _libc()

    def enter() -> None:
        if libc.setns(fd, CLONE_NEWNET) != 0:
            raise OSError(ctypes.get_errno(), f"cannot enter network namespace {netns}")

    try:
        return _fork_call(enter, fn, args)
    finally:
        os.close(fd)


def call_in_scratch_netns(fn: Callable[..., T], *args: Any) -> T:
    """``fn(*args)`` in a forked child in a new unnamed namespace, gone when it exits."""
    libc = _libc()

    def enter() -> None:
        if libc.unshare(CLONE_NEWNET) != 0:
            raise OSError(ctypes.get_errno(), "cannot create a network namespace (unshare)")

    return _fork_call(enter, fn, args)


def write_sysctl(key: str, value: str) -> None:
    """Write ``/proc/sys/<key>`` (dots as slashes) in the calling process's namespace."""
    Path("/proc/sys", *key.split(".")).write_text(value)
