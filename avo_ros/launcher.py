"""``avo launch sim|hardware``: a supervisor that runs the node graph as separate processes.

The node modules of a target are listed in ``cfg["ros"]["launcher"]["targets"][target]["nodes"]``;
each is started as ``python -m MODULE --params FILE`` where FILE is a parameter file the
launcher writes: the user's parameter file (if any) plus ``ros.use_sim_time`` of the target,
so every node reads the same configuration. Every line a node prints is prefixed with the
node's module name.

Policy:

- Before starting anything, every module must be importable and the parameter file must
  load; otherwise the launcher says which and exits 2.
- Ctrl-C or SIGTERM to the launcher: every node gets SIGINT; survivors get SIGTERM after
  ``sigint_timeout_s`` and SIGKILL after ``sigterm_timeout_s`` more (defaults: 2.0 + 1.0 s,
  so the graph is down within 5 s); a node still running then first prints its threads'
  stacks (SIGUSR1, see ``avo_rclpy.run_node``). Exit code 0.
- A node that exits by itself (crash or not) ends the launch: the launcher names it and its
  exit code, stops the others as above and exits 1.

Run: ``avo launch sim [--params FILE]`` or ``python -m avo_ros.launcher sim [--params FILE]``.
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any, TextIO

import yaml

from avo_core.config import ConfigError, load_config


class LaunchError(RuntimeError):
    """The graph cannot be launched (unknown target, missing module, bad parameter file)."""


class NodeProcess:
    """One launched node: the process and the thread that copies its output, prefixed."""

    def __init__(self, module: str, params: Path, out: TextIO, lock: threading.Lock) -> None:
        self.module = module
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        self.proc = subprocess.Popen(
            # avo_ros.start: a Ctrl-C while the node still imports stops it cleanly too
            [sys.executable, "-m", "avo_ros.start", module, "--params", str(params)],
            stdin=subprocess.DEVNULL,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            env=env,
            start_new_session=True,  # a terminal's Ctrl-C reaches the launcher only; it stops the nodes
            text=True,
            bufsize=1,
        )
        self._out, self._lock = out, lock
        self._reader = threading.Thread(target=self._copy, name=f"out:{module}", daemon=True)
        self._reader.start()

    def _copy(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            with self._lock:
                self._out.write(f"[{self.module}] {line.rstrip()}\n")
                self._out.flush()

    @property
    def pid(self) -> int:
        return self.proc.pid

    def alive(self) -> bool:
        return self.proc.poll() is None

    def join_output(self, timeout: float = 1.0) -> None:
        self._reader.join(timeout)


class Launcher:
    """Start, supervise and stop the nodes of one target."""

    def __init__(
        self, target: str, params: str | Path | None = None, out: TextIO | None = None, emulate: bool = False
    ) -> None:
        self.out = out or sys.stdout
        self._lock = threading.Lock()
        try:
            cfg = load_config(params)
        except ConfigError as exc:
            raise LaunchError(str(exc)) from None
        lcfg = cfg["ros"]["launcher"]
        targets = lcfg["targets"]
        if target not in targets:
            raise LaunchError(f"unknown launch target '{target}'; targets: {', '.join(targets)}")
        self.target = target
        if emulate and not targets[target]["hardware_bridges"]:
            raise LaunchError(
                f"--emulate runs the hardware bridges against emulators; target '{target}' has none"
            )
        self.sigint_timeout = float(lcfg["sigint_timeout_s"])
        self.sigterm_timeout = float(lcfg["sigterm_timeout_s"])
        self.poll = float(lcfg["poll_period_s"])
        # The nodes' parameter file: the user's overrides + this target's sim-time switch
        # (+ the hardware bridges' dry-run switch with --emulate).
        user: dict[str, Any] = {}
        if params is not None:
            user = yaml.safe_load(Path(params).read_text(encoding="utf-8")) or {}
        user.setdefault("ros", {})["use_sim_time"] = bool(targets[target]["use_sim_time"])
        if emulate:
            user.setdefault("hardware", {})["emulate"] = True
        self._tmp = tempfile.TemporaryDirectory(prefix="avo_launch_")
        self.params_file = Path(self._tmp.name) / f"{target}_params.yaml"
        self.params_file.write_text(yaml.safe_dump(user, sort_keys=False), encoding="utf-8")
        try:
            node_cfg = load_config(self.params_file)
        except ConfigError as exc:
            raise LaunchError(str(exc)) from None
        # Hardware targets start the bridges the lab's configuration names (direct CAN or
        # Wonik's stack, + the Vicon adapter), then the graph's own nodes.
        bridges: list[str] = []
        if targets[target]["hardware_bridges"]:
            bridges = bridge_modules(node_cfg)
        self.modules: list[str] = bridges + list(targets[target]["nodes"])
        missing = [m for m in self.modules if _no_module(m)]
        if missing:
            raise LaunchError(
                f"target '{target}' lists node modules that are not installed: {', '.join(missing)} "
                "(edit ros.launcher.targets in your parameter file)"
            )
        self.nodes: list[NodeProcess] = []
        self._stop_requested = threading.Event()

    def say(self, text: str) -> None:
        with self._lock:
            self.out.write(f"[launcher] {text}\n")
            self.out.flush()

    def start(self) -> None:
        for module in self.modules:
            node = NodeProcess(module, self.params_file, self.out, self._lock)
            self.nodes.append(node)
            self.say(f"started {module} (pid {node.pid})")

    def request_stop(self, *_: Any) -> None:
        self._stop_requested.set()

    def wait(self) -> NodeProcess | None:
        """Block until a stop is requested (returns None) or a node exits (returns it)."""
        while not self._stop_requested.is_set():
            for node in self.nodes:
                if not node.alive():
                    return node
            self._stop_requested.wait(self.poll)
        return None

    def stop(self) -> dict[str, int]:
        """SIGINT all, then SIGTERM, then SIGKILL the survivors; returns module -> exit code."""
        for sig, timeout in ((signal.SIGINT, self.sigint_timeout), (signal.SIGTERM, self.sigterm_timeout)):
            alive = [n for n in self.nodes if n.alive()]
            if not alive:
                break
            if sig == signal.SIGTERM:
                self.say(f"still running after SIGINT: {', '.join(n.module for n in alive)}; sending SIGTERM")
            for n in alive:
                n.proc.send_signal(sig)
            deadline = time.monotonic() + timeout
            while time.monotonic() < deadline and any(n.alive() for n in alive):
                time.sleep(0.02)
        stuck = [n for n in self.nodes if n.alive()]
        dump = getattr(signal, "SIGUSR1", None)  # run_node prints every thread's stack on it
        for n in stuck:
            self.say(
                f"{n.module} ignored SIGINT and SIGTERM; "
                + ("its threads' stacks, then SIGKILL" if dump is not None else "killing it")
            )
            if dump is not None:
                n.proc.send_signal(dump)
        if stuck and dump is not None:
            time.sleep(0.3)  # for the stacks to reach the output
        for n in stuck:
            n.proc.kill()
            n.proc.wait()
        deadline = time.monotonic() + 0.5
        for n in self.nodes:  # the last lines of their output
            n.join_output(max(0.0, deadline - time.monotonic()))
        return {n.module: int(n.proc.returncode) for n in self.nodes}

    def run(self) -> int:
        """Start, supervise until Ctrl-C / SIGTERM or a node's exit, stop; the exit code."""
        previous = {s: signal.signal(s, self.request_stop) for s in (signal.SIGINT, signal.SIGTERM)}
        try:
            self.say(f"target '{self.target}': {', '.join(self.modules)}")
            self.start()
            died = self.wait()
            if died is not None:
                code = died.proc.returncode
                self.say(f"node {died.module} exited with code {code}; stopping the others")
            else:
                self.say("stopping all nodes")
            t0 = time.monotonic()
            codes = self.stop()
            self.say(
                "stopped: "
                + ", ".join(f"{m} ({c})" for m, c in codes.items())
                + f" in {time.monotonic() - t0:.2f} s"
            )
            return 1 if died is not None else 0
        finally:
            for s, h in previous.items():
                signal.signal(s, h)
            self._tmp.cleanup()


def bridge_modules(cfg: dict[str, Any], emulate: bool | None = None) -> list[str]:
    """The modules ``ros.launcher.bridges`` names for the lab's ``hardware.bridge`` (``emulate``,
    default ``hardware.emulate``: the emulated hand and Vicon), each runnable as
    ``python -m MODULE --params FILE``."""
    hw, plans = cfg["hardware"], cfg["ros"]["launcher"]["bridges"]
    emulate = bool(hw["emulate"]) if emulate is None else emulate
    labs = [k for k in plans if k != "emulate"]
    if hw["bridge"] not in labs:
        raise LaunchError(f"hardware.bridge is {hw['bridge']!r}; use one of {', '.join(labs)}")
    return list(plans["emulate" if emulate else hw["bridge"]])


def _no_module(module: str) -> bool:
    try:
        return importlib.util.find_spec(module) is None
    except ModuleNotFoundError:
        return True


def launch(target: str, params: str | None, emulate: bool = False) -> int:
    try:
        launcher = Launcher(target, params, emulate=emulate)
    except LaunchError as exc:
        print(f"avo launch: {exc}", file=sys.stderr)
        return 2
    return launcher.run()


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="Launch the avo node graph (sim or hardware)")
    parser.add_argument("target", help="launch target in ros.launcher.targets (sim, hardware)")
    parser.add_argument("--params", default=None, help="YAML parameter file overriding the shipped config")
    parser.add_argument("--emulate", action="store_true", help="hardware: run the bridges against emulators")
    args = parser.parse_args(argv)
    return launch(args.target, args.params, args.emulate)


if __name__ == "__main__":
    raise SystemExit(main())
