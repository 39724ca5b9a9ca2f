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
- A node that exits by itself (crash, kill or not) gets its module's ``on_exit`` policy
  (``ros.launcher.on_exit``, unlisted modules ``default_on_exit``): ``restart`` starts it again
  after ``restart_delay_s`` (logged: "node M exited with code C; restarting it ..."), at most
  ``restart_limit`` times within ``restart_window_s``; ``stop_all`` (and a restart past the limit)
  ends the launch: the launcher names it and its exit code, stops the others as above and exits 1.
- Network (:mod:`avo_core.network`): the nodes get ``ros.network``'s domain id and discovery
  range where the environment sets none (the second line says which). A hardware target refuses
  discovery beyond this machine (``SUBNET``, ``ROS_STATIC_PEERS``) unless ``allow_network``
  (``--allow-network``): Fast DDS here has no DDS security, so anyone on that network could
  command the hand.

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
from avo_core.network import NetworkError, apply_network_defaults, network_exposure

EXIT_POLICIES = ("restart", "stop_all")


class LaunchError(RuntimeError):
    """The graph cannot be launched (unknown target, missing module, bad parameter file)."""


SUPERVISOR_ENV = "AVO_SUPERVISOR_PID"


def start_supervised(args: list[str]) -> subprocess.Popen:
    """``python -m avo_ros.launcher *args`` for a tool that reads its output (a bench, ``avo demo``,
    the fault rig): the launcher stops its nodes once this process is gone (a crash, SIGKILL), so
    no graph outlives the tool that started it, to answer the next graph's calls on its domain."""
    return subprocess.Popen(
        [sys.executable, "-m", "avo_ros.launcher", *args],
        stdin=subprocess.DEVNULL,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        env=dict(os.environ, **{SUPERVISOR_ENV: str(os.getpid())}),
        text=True,
        bufsize=1,
    )


def stop_launch(proc: subprocess.Popen, timeout: float = 10.0) -> None:
    """Stop a launcher process still running as Ctrl-C does (its nodes stop with it), SIGKILL
    after ``timeout`` s; reaped either way."""
    if proc.poll() is not None:
        return
    proc.send_signal(signal.SIGINT)
    try:
        proc.wait(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


class NodeProcess:
    """One launched node: the process and the thread that copies its output, prefixed."""

    def __init__(
        self, module: str, params: Path, out: TextIO, lock: threading.Lock, env: dict[str, str] | None = None
    ) -> None:
        self.module = module
        # AVO_LAUNCHER_PID: run_node stops the node when its launcher is gone (even SIGKILLed)
        env = dict(
            os.environ if env is None else env, PYTHONUNBUFFERED="1", AVO_LAUNCHER_PID=str(os.getpid())
        )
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
        for (
            line
        ) in self.proc.stdout:  # drained even when our own output is gone: a full pipe would block the node
            with self._lock:
                _write(self._out, f"[{self.module}] {line.rstrip()}\n")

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
        self,
        target: str,
        params: str | Path | None = None,
        out: TextIO | None = None,
        emulate: bool = False,
        allow_network: bool = False,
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
        self.on_exit: dict[str, str] = dict(lcfg["on_exit"])
        self.default_on_exit = str(lcfg["default_on_exit"])
        for key, policy in [*self.on_exit.items(), ("", self.default_on_exit)]:
            if policy not in EXIT_POLICIES:
                where = f"ros.launcher.on_exit.{key}" if key else "ros.launcher.default_on_exit"
                raise LaunchError(f"{where} is '{policy}'; use one of {', '.join(EXIT_POLICIES)}")
        self.restart_limit = int(lcfg["restart_limit"])
        self.restart_window = float(lcfg["restart_window_s"])
        self.restart_delay = float(lcfg["restart_delay_s"])
        self._restarts: dict[str, list[float]] = {}
        # The nodes' network: ros.network where the environment names none.
        self.env = dict(os.environ)
        # start_supervised's caller: when it is gone, wait() stops the graph
        text = self.env.pop(SUPERVISOR_ENV, "")
        self.supervisor = int(text) if text.isdigit() else None
        try:
            self.network = apply_network_defaults(cfg, self.env)
        except NetworkError as exc:
            raise LaunchError(str(exc)) from None
        exposure = network_exposure(self.env)
        if exposure and targets[target]["hardware_bridges"] and not allow_network:
            raise LaunchError(
                f"refusing to start the hardware graph with discovery beyond this machine ({exposure}): "
                "Fast DDS here has no DDS security, so any process on that network could command the hand. "
                "Use ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST (ros.network.discovery_range), or pass "
                "--allow-network if the network is the lab's own (README, Security)"
            )
        if exposure:
            self.network += f"; discovery reaches other machines ({exposure})"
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
            _write(self.out, f"[launcher] {text}\n")

    def _spawn(self, module: str) -> NodeProcess:
        node = NodeProcess(module, self.params_file, self.out, self._lock, self.env)
        self.say(f"started {module} (pid {node.pid})")
        return node

    def start(self) -> None:
        for module in self.modules:
            self.nodes.append(self._spawn(module))

    def policy(self, module: str) -> str:
        return self.on_exit.get(module, self.default_on_exit)

    def handle_exit(self, node: NodeProcess) -> bool:
        """Apply ``node``'s on_exit policy; True when it was restarted (the launch goes on)."""
        code = node.proc.returncode
        if self.policy(node.module) != "restart":
            self.say(f"node {node.module} exited with code {code}; stopping the others")
            return False
        now = time.monotonic()
        recent = [t for t in self._restarts.get(node.module, []) if now - t <= self.restart_window]
        if len(recent) >= self.restart_limit:
            self.say(
                f"node {node.module} exited with code {code}, restarted {len(recent)} times within "
                f"{self.restart_window:g} s (ros.launcher.restart_limit); stopping the others"
            )
            return False
        recent.append(now)
        self._restarts[node.module] = recent
        self.say(
            f"node {node.module} exited with code {code}; restarting it (on_exit: restart, "
            f"{len(recent)} of {self.restart_limit} within {self.restart_window:g} s)"
        )
        node.join_output(0.2)
        if self._stop_requested.wait(self.restart_delay):
            return True  # a stop came meanwhile: run() stops the rest
        self.nodes[self.nodes.index(node)] = self._spawn(node.module)
        return True

    def request_stop(self, *_: Any) -> None:
        self._stop_requested.set()

    def wait(self) -> NodeProcess | None:
        """Block until a stop is requested (returns None) or a node exits (returns it)."""
        while not self._stop_requested.is_set():
            for node in self.nodes:
                if not node.alive():
                    return node
            if self.supervisor is not None and os.getppid() != self.supervisor:
                self.say(f"the process that started this launcher (pid {self.supervisor}) is gone")
                return None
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
            self.say(f"network: {self.network}")
            self.start()
            try:
                while True:
                    died = self.wait()
                    if died is None or not self.handle_exit(died):
                        break
            except BaseException:
                self.stop()  # never leave the nodes running
                raise
            if died is None:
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


def _write(out: TextIO, text: str) -> None:
    """Write and flush; an output that is gone (its reader died: a broken pipe) is ignored, so the
    launcher still stops its nodes."""
    try:
        out.write(text)
        out.flush()
    except (OSError, ValueError):
        pass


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


def launch(target: str, params: str | None, emulate: bool = False, allow_network: bool = False) -> int:
    try:
        launcher = Launcher(target, params, emulate=emulate, allow_network=allow_network)
    except LaunchError as exc:
        print(f"avo launch: {exc}", file=sys.stderr)
        return 2
    return launcher.run()


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="Launch the avo node graph (sim or hardware)")
    parser.add_argument("target", help="launch target in ros.launcher.targets (sim, hardware)")
    parser.add_argument("--params", default=None, help="YAML parameter file overriding the shipped config")
    parser.add_argument("--emulate", action="store_true", help="hardware: run the bridges against emulators")
    parser.add_argument(
        "--allow-network", action="store_true", help="hardware: allow discovery beyond this machine"
    )
    args = parser.parse_args(argv)
    return launch(args.target, args.params, args.emulate, args.allow_network)


if __name__ == "__main__":
    raise SystemExit(main())
