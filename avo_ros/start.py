"""``python -m avo_ros.start [--nice N] MODULE ARGS...``: run a node module as ``__main__``,
stoppable while it still imports, at the launcher's scheduling priority for it.

The launcher starts every node through this. A node's imports (torch, rclpy, pybullet) take
seconds; a Ctrl-C or SIGTERM in that time would otherwise end in a KeyboardInterrupt traceback
(or no clean-up at all). Here SIGINT and SIGTERM end the process with exit code 0 and one line
until :func:`avo_rclpy.node.run_node` installs the node's own handlers: nothing of the node
exists yet, so there is nothing to clean up. (Here, not in avo_rclpy: importing that package
imports rclpy, and a signal in that time would land before the handlers.)

``--nice N`` lowers the process's priority (``os.nice``) before anything is imported, so every
thread it starts inherits it (``ros.launcher.targets.<target>.nice``).
"""

from __future__ import annotations

import os
import runpy
import signal
import sys

_MODULE = "avo_ros.start"


def _stop_while_importing(signum: int, _frame: object) -> None:
    name = signal.Signals(signum).name
    sys.stderr.write(f"[{_MODULE}] {name} while starting up: stopped\n")
    sys.stderr.flush()
    os._exit(0)


_USAGE = (
    "usage: python -m avo_ros.start [--nice N] MODULE [ARGS...] (MODULE: a node, e.g. avo_ros.sequencer;"
    " N: 0..19, lower priority)\n"
)


def main() -> None:
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, _stop_while_importing)
    argv = sys.argv[1:]
    if argv[:1] == ["--nice"]:
        try:
            niceness = int(argv[1])
        except (IndexError, ValueError):
            niceness = -1
        if not 0 <= niceness <= 19:
            sys.stderr.write(f"--nice needs an integer 0..19 (got {argv[1:2]}); " + _USAGE)
            raise SystemExit(2)
        os.nice(niceness)
        argv = argv[2:]
    if not argv or argv[0].startswith("-"):
        sys.stderr.write(_USAGE)
        raise SystemExit(2)
    global _MODULE
    module = _MODULE = argv[0]
    sys.argv = [module, *argv[1:]]
    runpy.run_module(module, run_name="__main__", alter_sys=True)


if __name__ == "__main__":
    main()
