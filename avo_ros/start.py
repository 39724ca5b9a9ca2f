"""``python -m avo_ros.start MODULE ARGS...``: run a node module as ``__main__``, stoppable while
it still imports.

The launcher starts every node through this. A node's imports (torch, rclpy, pybullet) take
seconds; a Ctrl-C or SIGTERM in that time would otherwise end in a KeyboardInterrupt traceback
(or no clean-up at all). Here SIGINT and SIGTERM end the process with exit code 0 and one line
until :func:`avo_rclpy.node.run_node` installs the node's own handlers: nothing of the node
exists yet, so there is nothing to clean up. (Here, not in avo_rclpy: importing that package
imports rclpy, and a signal in that time would land before the handlers.)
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


def main() -> None:
    if len(sys.argv) < 2 or sys.argv[1].startswith("-"):
        sys.stderr.write(
            "usage: python -m avo_ros.start MODULE [ARGS...] (MODULE: a node, e.g. avo_ros.sequencer)\n"
        )
        raise SystemExit(2)
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, _stop_while_importing)
    global _MODULE
    module = _MODULE = sys.argv[1]
    sys.argv = [module, *sys.argv[2:]]
    runpy.run_module(module, run_name="__main__", alter_sys=True)


if __name__ == "__main__":
    main()
