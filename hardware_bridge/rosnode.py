"""What the hardware_bridge nodes share beyond :mod:`avo_rclpy` (QoS profiles, ``run_node``, stamps):
a logger for the rclpy-free driver code that never runs rclpy's logging in the caller's thread.

Why a queue: every rclpy log call finds its caller with ``inspect.getframeinfo`` (``_find_caller``
walks the frames, reads their source, maps files to modules with ``realpath`` over
``sys.modules``). In the driver's loop thread that cost is the loop not running: stacks dumped
at a stall (``hardware.driver.stall_dump_ms``) of `avo launch hardware --emulate` showed the loop
thread inside ``_find_caller`` for 200-340 ms at start-up (the first calls, while five other
nodes started on the 2 cores), long enough to trip the silent-bus check, and every later
``[late] position set`` warning making the next set late. :class:`QueuedLog` takes the message
(a C-level ``SimpleQueue.put``) and a thread of its own calls the node's logger.
"""

from __future__ import annotations

import logging
import queue
import sys
import threading

from rclpy.node import Node


class QueuedLog:
    """``log(level, message)`` for the driver: queued here, written by a logging thread.

    ``close()`` writes what is still queued and stops the thread; messages after it (the servo-off
    on exit) are written directly, to stderr once the node's context is shut down.
    """

    _STOP = (0, "")

    def __init__(self, node: Node) -> None:
        self._node = node
        self._log = node.get_logger()
        self._queue: queue.SimpleQueue[tuple[int, str]] = queue.SimpleQueue()
        self._closed = False
        self._thread = threading.Thread(target=self._run, name="driver-log", daemon=True)
        self._thread.start()

    def __call__(self, level: int, msg: str) -> None:
        if self._closed:
            self._write(level, msg)
        else:
            self._queue.put((level, msg))

    def close(self, timeout: float = 1.0) -> None:
        if self._closed:
            return
        self._closed = True
        self._queue.put(self._STOP)
        self._thread.join(timeout)

    def _run(self) -> None:
        while True:
            item = self._queue.get()
            if item is self._STOP:
                return
            self._write(*item)

    def _write(self, level: int, msg: str) -> None:
        if not self._node.context.ok():  # after shutdown (the servo-off on exit): rosout is gone
            name = logging.getLevelName(level)
            print(f"[{name}] [{self._node.get_name()}]: {msg}", file=sys.stderr, flush=True)
        elif level >= logging.ERROR:
            self._log.error(msg)
        elif level >= logging.WARNING:
            self._log.warning(msg)
        else:
            self._log.info(msg)
