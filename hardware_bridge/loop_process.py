"""The CAN driver's loop in a process of its own, with no rclpy in it.

Why: rclpy's ``Publisher.publish`` keeps the GIL while Fast DDS blocks in the write, and Fast DDS
blocks a writer while it matches endpoints. Stacks dumped at the start-up silent-bus faults of
`avo launch hardware --emulate` (``hardware.driver.stall_dump_ms``; gaps of 337-355 ms, each
just as the planner's publisher matched the driver) showed the node's main thread inside the
diagnostics publisher's ``publish`` and the CAN loop thread waiting at a Python line: no thread
of the node's process ran meanwhile, so a loop thread cannot be shielded there. A new
subscriber (``avo topic echo`` during a task) can do the same to a real hand. Here the loop,
the bus (and the emulated hand with ``--emulate``) live in a child process; the node exchanges
messages with it over a socket pair and only ever waits on that.

``python -m hardware_bridge.loop_process FD`` is the child (the node starts it); it ignores
SIGINT/SIGTERM (the node stops it) and stops the driver, servos off, when the node asks or
when the node's end of the socket closes (the node died; then it says so on stderr, which it
shares with the node: the launcher prints the line under the node's name).

Messages (pickled tuples): node -> loop ``("cfg", cfg, emulate)`` first, then ``("call", id,
method, args)``; loop -> node ``("ready", where)`` or ``("error", kind, message)``, then
``("state", DriverState)`` (the newest only: a state the node has not taken yet is replaced),
``("log", level, message)`` and ``("reply", id, value)``.
"""

from __future__ import annotations

import collections
import itertools
import logging
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from multiprocessing.connection import Connection
from typing import Any

import can

from avo_core.robots.command_policy import CommandResult
from hardware_bridge.driver import AllegroDriver, DriverState
from hardware_bridge.emulator import HandEmulator

_CALLS = ("command", "lib_cmd", "status", "status_key")


def open_bus(cfg: dict[str, Any], emulate: bool) -> can.BusABC:
    c = cfg["hardware"]["can"]
    if emulate:
        return can.Bus(interface="virtual", channel=cfg["hardware"]["emulator"]["channel"])
    try:
        return can.Bus(interface=c["interface"], channel=c["channel"], bitrate=int(c["bitrate"]))
    except (can.CanError, OSError, ValueError) as exc:
        raise OSError(
            f"cannot open CAN {c['interface']}:{c['channel']} ({exc}); check the cable and "
            "`ip link show`, set hardware.can.interface/channel, or run with --emulate"
        ) from None


class LoopProcess:
    """The node's handle on the loop process: ``command``, ``lib_cmd``, ``status``,
    ``status_key`` and ``stop`` as on :class:`AllegroDriver`; states arrive at ``on_cycle`` and
    the driver's log lines at ``log``, both on a reader thread.

    ``on_exit(code)`` is called (reader thread) if the loop process ends by itself."""

    def __init__(
        self,
        cfg: dict[str, Any],
        emulate: bool,
        on_cycle: Callable[[DriverState], None],
        log: Callable[[int, str], None],
        on_exit: Callable[[int | None], None],
        start_timeout: float = 30.0,
    ) -> None:
        ours, theirs = socket.socketpair()
        self._proc = subprocess.Popen(
            [sys.executable, "-m", "hardware_bridge.loop_process", str(theirs.fileno())],
            pass_fds=[theirs.fileno()],
            stdin=subprocess.DEVNULL,
        )
        theirs.close()
        self._conn = Connection(ours.detach())
        self._on_cycle, self._log, self._on_exit = on_cycle, log, on_exit
        self._replies: dict[int, Any] = {}
        self._cv = threading.Condition()
        self._ids = itertools.count()
        self._send_lock = threading.Lock()
        self._stopping = False
        self._conn.send(("cfg", cfg, emulate))
        if not self._conn.poll(start_timeout):
            self._kill()
            raise OSError(f"the CAN loop process did not start within {start_timeout:g} s")
        try:
            first = self._conn.recv()
        except (EOFError, OSError):
            code = self._proc.wait(5)
            raise OSError(
                f"the CAN loop process exited at start-up (code {code}); see its output above"
            ) from None
        if first[0] == "error":  # a bad setting (ValueError) or no bus (OSError), as in-process
            self._proc.wait(5)
            raise (ValueError if first[1] == "ValueError" else OSError)(first[2])
        self.where: str = first[1]
        self._reader = threading.Thread(target=self._read, name="can-loop-reader", daemon=True)
        self._reader.start()

    @property
    def pid(self) -> int:
        return self._proc.pid

    def _read(self) -> None:
        failed = 0
        while True:
            try:
                msg = self._conn.recv()
            except (EOFError, OSError):
                break
            kind = msg[0]
            if kind == "state":
                try:
                    self._on_cycle(msg[1])
                except Exception as exc:  # a failed publication must not end the driver's log and replies
                    failed += 1
                    if failed == 1:  # once: at 333 Hz a lasting fault would flood the log
                        self._log(logging.ERROR, f"[loop] a driver state was not published: {exc!r}")
            elif kind == "log":
                self._log(msg[1], msg[2])
            elif kind == "reply":
                with self._cv:
                    self._replies[msg[1]] = msg[2]
                    self._cv.notify_all()
        code = self._proc.wait()
        with self._cv:
            stopping = self._stopping
            self._cv.notify_all()
        if not stopping:
            self._on_exit(code)

    def _call(self, method: str, *args: Any, timeout: float = 2.0) -> Any:
        """The loop process's answer; ConnectionError once it is gone, TimeoutError if it is slow."""
        call_id = next(self._ids)
        try:
            with self._send_lock:
                self._conn.send(("call", call_id, method, args))
        except OSError:
            raise ConnectionError(self._gone()) from None
        with self._cv:
            self._cv.wait_for(lambda: call_id in self._replies or not self._reader.is_alive(), timeout)
            if call_id in self._replies:
                return self._replies.pop(call_id)
        if not self._reader.is_alive():
            raise ConnectionError(self._gone())
        raise TimeoutError(f"the CAN loop process did not answer {method} within {timeout:g} s")

    def _gone(self) -> str:
        return f"the CAN loop process is gone (exit code {self._proc.poll()})"

    def command(self, names: Any, positions: Any, velocities: Any = (), efforts: Any = ()) -> CommandResult:
        return self._call("command", list(names), list(positions), list(velocities), list(efforts))

    def lib_cmd(self, word: str) -> CommandResult:
        return self._call("lib_cmd", word)

    def status(self) -> dict[str, Any]:
        return self._call("status")

    def status_key(self) -> tuple:
        return self._call("status_key")

    def stop(self, timeout: float = 3.0) -> None:
        """Servos off and the loop process gone (killed after ``timeout``)."""
        with self._cv:
            self._stopping = True
        try:
            with self._send_lock:
                self._conn.send(("call", -1, "stop", ()))
        except OSError:
            pass
        try:
            self._proc.wait(timeout)
        except subprocess.TimeoutExpired:
            self._kill()
        self._reader.join(1.0)
        self._conn.close()

    def _kill(self) -> None:
        self._proc.kill()
        self._proc.wait()


class _Outbox:
    """The loop process's one writer: log lines and replies in order, then the newest state."""

    def __init__(self, conn: Connection) -> None:
        self._conn = conn
        self._cv = threading.Condition()
        self._queue: collections.deque[tuple] = collections.deque()
        self._state: DriverState | None = None
        self._closed = False
        self._thread = threading.Thread(target=self._run, name="can-loop-outbox", daemon=True)
        self._thread.start()

    def put(self, msg: tuple) -> None:
        with self._cv:
            self._queue.append(msg)
            self._cv.notify()

    def state(self, s: DriverState) -> None:  # the driver loop's on_cycle
        with self._cv:
            self._state = s
            self._cv.notify()

    def log(self, level: int, message: str) -> None:  # the driver's log
        self.put(("log", level, message))

    def close(self, timeout: float = 2.0) -> None:
        with self._cv:
            self._closed = True
            self._cv.notify()
        self._thread.join(timeout)

    def _run(self) -> None:
        while True:
            with self._cv:
                while not self._queue and self._state is None and not self._closed:
                    self._cv.wait()
                out = list(self._queue)
                self._queue.clear()
                state, self._state = self._state, None
                closed = self._closed
            try:
                for msg in out:
                    self._conn.send(msg)
                if state is not None:
                    self._conn.send(("state", state))
            except OSError:  # the node is gone
                return
            if closed:
                return


def real_time_priority(priority: Any) -> tuple[int, str] | None:
    """``hardware.driver.rt_priority``: SCHED_FIFO at ``priority`` (1-99) for this thread and
    the threads started after it; 0 leaves normal scheduling. Returns the log line to send.

    Why: Linux's autogroup shares the CPU equally between sessions, and every node of the
    graph is a session of its own, so a nice value only ranks threads inside one node; a
    real-time policy runs the loop (and, with ``--emulate``, the emulated hand) whenever it is
    ready, whatever else the machine runs. The loop sleeps in every receive, so it never holds
    a CPU for long (and the kernel keeps 5 % for other tasks: ``sched_rt_runtime_us``).
    """
    if isinstance(priority, bool) or not isinstance(priority, int) or not 0 <= priority <= 99:
        raise ValueError(
            f"hardware.driver.rt_priority must be an integer 0..99 (0: normal scheduling), got {priority!r}"
        )
    if priority == 0:
        return None
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except (OSError, AttributeError) as exc:
        return (
            logging.WARNING,
            f"[loop] cannot run at real-time priority {priority} ({exc}): normal scheduling, so other "
            "processes can delay the loop; allow it with CAP_SYS_NICE or an `rtprio` entry in "
            "/etc/security/limits.conf (ulimit -r), or set hardware.driver.rt_priority: 0",
        )
    return logging.INFO, f"[loop] real-time priority SCHED_FIFO {priority} (hardware.driver.rt_priority)"


def serve(fd: int) -> int:
    """The loop process: build the driver from the node's configuration and serve its calls."""
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, signal.SIG_IGN)  # the node stops this process; its own signal stops the node
    conn = Connection(fd)
    try:
        _, cfg, emulate = conn.recv()
    except (EOFError, OSError):
        return 1
    # hardware.driver.switch_interval_ms: how long a thread here waits for the GIL at most
    switch_ms = float(cfg["hardware"]["driver"]["switch_interval_ms"])
    if switch_ms > 0:
        sys.setswitchinterval(switch_ms / 1000.0)
    # Before any thread starts: the driver's, the emulated hand's and the outbox inherit it.
    try:
        scheduling = real_time_priority(cfg["hardware"]["driver"]["rt_priority"])
    except ValueError as exc:
        out = _Outbox(conn)
        out.put(("error", "ValueError", str(exc)))
        out.close()
        return 2
    out = _Outbox(conn)
    emulator: HandEmulator | None = None
    try:
        emulator = HandEmulator(cfg, interface="virtual").start() if emulate else None
        bus = open_bus(cfg, emulate)
        try:
            driver = AllegroDriver(cfg, bus=bus, on_cycle=out.state, log=out.log, owns_bus=True)
        except Exception:
            bus.shutdown()
            raise
    except (OSError, ValueError) as exc:
        if emulator is not None:
            emulator.stop()
        out.put(("error", "ValueError" if isinstance(exc, ValueError) else "OSError", str(exc)))
        out.close()
        return 2
    driver.start()
    where = "the in-process emulator" if emulate else f"{cfg['hardware']['can']['channel']}"
    out.put(("ready", f"{where} (loop process {os.getpid()})"))
    if scheduling is not None:  # (after "ready": the node takes the first message as the answer)
        out.log(*scheduling)
    node_gone = False
    try:
        while True:
            try:
                _, call_id, method, args = conn.recv()
            except (EOFError, OSError):
                node_gone = True
                break  # the node died: servos off
            if method == "stop":
                break
            if method not in _CALLS:
                out.log(logging.ERROR, f"[loop] unknown call {method!r} ignored")
                continue
            value = getattr(driver, method)(*args)
            if method == "status" and emulator is not None:  # a low rate: the driver's or the hand's?
                value["emulator"] = {
                    "position_sets_sent": emulator.position_sets_sent,
                    "position_stalls": emulator.position_stalls,
                }
            out.put(("reply", call_id, value))
    finally:
        driver.stop()
        if node_gone:  # nobody reads the driver's log any more: say it on the node's (inherited) stderr
            servos = None
            if emulator is not None:  # the servo-off frame reaches the emulated hand on its receive thread
                end = time.monotonic() + 1.0
                while emulator.servo_on and time.monotonic() < end:
                    time.sleep(0.01)
                servos = "on" if emulator.servo_on else "off"
            hand = "" if servos is None else f"; the emulated hand's servos: {servos}"
            sys.stderr.write(
                f"[loop] [fault] the driver node is gone (its socket closed): servos switched off{hand}\n"
            )
            sys.stderr.flush()
        if emulator is not None:
            emulator.stop()
        out.close()
        conn.close()
    return 0


if __name__ == "__main__":
    if len(sys.argv) != 2 or not sys.argv[1].isdigit():
        sys.stderr.write(
            "usage: python -m hardware_bridge.loop_process FD (started by hardware_bridge.allegro_can)\n"
        )
        raise SystemExit(2)
    raise SystemExit(serve(int(sys.argv[1])))
