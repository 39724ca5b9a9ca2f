"""``ExitWatchdog``: end the process with a chosen exit status once a deadline passes, even while
another thread holds the GIL.

What it is for: Fast DDS 2.14 (the Jazzy wheels) can spin without end inside a participant's
destruction. rmw_fastrtps destroys the context's participant with its last node, and first clears
the participant's listener (``DomainParticipant::set_listener(nullptr)``), which waits for any
discovery callback in progress, with an infinite deadline. If one is running at that moment
(another participant's endpoints leaving: several tools or nodes stopping at once), the wait
becomes a busy loop that retakes the participant's mutex at once each time; the callback needs
that mutex to finish and starves (eProsima/Fast-DDS#6513). rclpy's ``destroy_node`` makes that
call holding the GIL, so no Python code runs again in the process: neither a ``threading.Timer``
nor a clean-up thread joined with a timeout ever gets to act. Seen in CI on 25 Dec 2026 (``avo
task start`` still in ``destroy_node`` 30 s after its SIGTERM), and here in 1 of 43 runs of
``tests/ros/test_tool_signals.py``, where gdb showed that pair of threads: the clean-up looping in
``set_listener``, a UDP receive thread blocked on the mutex in ``onReaderDiscovery``.

Used by the command-line tools (``avo_ros.tools.owning_the_process``) and by the graph's nodes
(``avo_rclpy.GraphNode`` run by ``run_node``), around rclpy's own clean-up only: a node's own
(the CAN driver's servo-off, its threads' joins) runs before, untimed.

How: a POSIX timer (``timer_create`` with ``SIGEV_THREAD``). At the deadline the C library starts
a thread of its own that calls ``_exit(status)``: no interpreter state is touched, so a held GIL
does not matter. Shortly before, faulthandler (also a C thread) prints every thread's Python stack
to stderr, which says where the process was stuck. Linux (glibc), 64-bit: what the ROS wheels run
on; elsewhere it raises ``OSError`` and the caller goes on without a watchdog.
"""

from __future__ import annotations

import ctypes
import faulthandler
import sys

# The stacks are printed this long before the exit, for them to reach stderr first.
_DUMP_LEAD_S = 0.2

_CLOCK_MONOTONIC = 1
_SIGEV_THREAD = 2


class _Sigval(ctypes.Union):
    _fields_ = [("sival_int", ctypes.c_int), ("sival_ptr", ctypes.c_void_p)]


class _SigevThread(ctypes.Structure):
    _fields_ = [("function", ctypes.c_void_p), ("attribute", ctypes.c_void_p)]


class _SigevUnion(ctypes.Union):
    # glibc pads struct sigevent to 64 bytes: 12 ints after its three leading fields on 64-bit
    _fields_ = [("pad", ctypes.c_int * 12), ("thread", _SigevThread)]


class _Sigevent(ctypes.Structure):
    _fields_ = [("value", _Sigval), ("signo", ctypes.c_int), ("notify", ctypes.c_int), ("un", _SigevUnion)]


class _Timespec(ctypes.Structure):
    _fields_ = [("sec", ctypes.c_long), ("nsec", ctypes.c_long)]


class _Itimerspec(ctypes.Structure):
    _fields_ = [("interval", _Timespec), ("value", _Timespec)]


def _libc() -> ctypes.CDLL:
    if not sys.platform.startswith("linux") or ctypes.sizeof(ctypes.c_void_p) != 8:
        bits = 8 * ctypes.sizeof(ctypes.c_void_p)
        raise OSError(f"ExitWatchdog needs 64-bit Linux (this is {sys.platform}, {bits}-bit)")
    libc = ctypes.CDLL(None, use_errno=True)  # glibc >= 2.34 has timer_* in libc itself
    if not hasattr(libc, "timer_create"):
        libc = ctypes.CDLL("librt.so.1", use_errno=True)
    libc.timer_create.argtypes = [ctypes.c_int, ctypes.POINTER(_Sigevent), ctypes.POINTER(ctypes.c_void_p)]
    libc.timer_settime.argtypes = [
        ctypes.c_void_p,
        ctypes.c_int,
        ctypes.POINTER(_Itimerspec),
        ctypes.POINTER(_Itimerspec),
    ]
    libc.timer_delete.argtypes = [ctypes.c_void_p]
    return libc


class _ExitTimer:
    """One armed timer that calls ``_exit(status)`` from a C-library thread after ``seconds``."""

    def __init__(self, seconds: float, status: int) -> None:
        self._libc = libc = _libc()
        event = _Sigevent()
        event.notify = _SIGEV_THREAD
        # The notify function is called as f(union sigval): on x86-64 and aarch64 an 8-byte union
        # of an int and a pointer travels in the first integer register, where _exit(int) reads
        # its argument.
        event.value.sival_int = status & 0xFF  # as exit() reports it: -1 is 255
        event.un.thread.function = ctypes.cast(libc._exit, ctypes.c_void_p).value
        self._timer = ctypes.c_void_p()
        if libc.timer_create(_CLOCK_MONOTONIC, ctypes.byref(event), ctypes.byref(self._timer)) != 0:
            raise OSError(ctypes.get_errno(), "timer_create failed")
        when = _Itimerspec()
        when.value.sec, when.value.nsec = divmod(max(1, round(seconds * 1e9)), 1_000_000_000)  # 0 disarms
        if libc.timer_settime(self._timer, 0, ctypes.byref(when), None) != 0:
            errno = ctypes.get_errno()
            libc.timer_delete(self._timer)
            raise OSError(errno, "timer_settime failed")

    def cancel(self) -> None:
        self._libc.timer_delete(self._timer)


class ExitWatchdog:
    """Armed on creation: the process ends with ``status`` once ``seconds`` have passed, whatever
    its threads are doing, every thread's Python stack printed to stderr just before; ``cancel``
    (or leaving its ``with`` block) disarms it. Flush what must not be lost before arming it:
    ``_exit`` flushes nothing. Raises ``OSError`` where there is no such timer (see the module)."""

    def __init__(self, seconds: float, status: int) -> None:
        if not seconds > _DUMP_LEAD_S:
            raise ValueError(f"ExitWatchdog: seconds must be > {_DUMP_LEAD_S}, got {seconds}")
        self._timer: _ExitTimer | None = _ExitTimer(seconds, status)
        self._dumping = False
        try:
            faulthandler.dump_traceback_later(seconds - _DUMP_LEAD_S, file=sys.stderr)
            self._dumping = True
        except (AttributeError, OSError, RuntimeError, ValueError):
            pass  # stderr is no file (captured): the exit still comes, without the stacks

    def cancel(self) -> None:
        if self._timer is not None:
            self._timer.cancel()
            self._timer = None
        if self._dumping:
            faulthandler.cancel_dump_traceback_later()
            self._dumping = False

    def __enter__(self) -> ExitWatchdog:
        return self

    def __exit__(self, *exc: object) -> None:
        self.cancel()


def flush_standard_streams() -> None:
    """Flush stdout and stderr before an ``_exit``; a stream that is gone (a closed pipe) is skipped."""
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):
            pass


def flush_and_arm(seconds: float, status: int, who: str) -> ExitWatchdog | None:
    """Flush the standard streams, then ``ExitWatchdog(seconds, status)``; None, with one line on
    stderr naming ``who``, where there is no such timer (the caller goes on without one)."""
    flush_standard_streams()
    try:
        return ExitWatchdog(seconds, status)
    except OSError as exc:
        print(f"{who}: the ROS clean-up runs without a watchdog: {exc}", file=sys.stderr)
        return None
