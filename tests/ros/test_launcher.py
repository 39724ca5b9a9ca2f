"""The launcher as a real process tree: start, prefixed output, clean stop, a dying node."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import yaml

from avo_ros.launcher import stop_launch

pytestmark = pytest.mark.ros

NODES = ["avo_ros.state_estimator", "avo_ros.sequencer", "avo_ros.value_server"]


_STARTED: list[Launch] = []


@pytest.fixture(autouse=True)
def _no_launch_outlives_its_test():
    """A test that fails before it stops its launch must not leave the graph running (the launcher
    has no supervisor here): Ctrl-C it, then SIGKILL."""
    yield
    while _STARTED:
        stop_launch(_STARTED.pop().proc)


class Launch:
    def __init__(
        self, tmp_path: Path, nodes=NODES, target: str = "sim", cli: bool = True, executor: str | None = None
    ) -> None:
        params = tmp_path / "params.yaml"
        ros: dict = {"launcher": {"targets": {target: {"nodes": nodes}}}}
        if executor is not None:
            ros["node"] = {"executor": executor}
        params.write_text(yaml.safe_dump({"ros": ros}))
        self.proc = subprocess.Popen(
            [
                sys.executable,
                "-m",
                *(["avo_core.cli", "launch"] if cli else ["avo_ros.launcher"]),
                target,
                "--params",
                str(params),
            ],
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        _STARTED.append(self)
        self.lines: list[str] = []
        self._t = threading.Thread(target=self._read, daemon=True)
        self._t.start()

    def _read(self) -> None:
        for line in self.proc.stdout:
            self.lines.append(line.rstrip())

    def wait_for(self, text: str, timeout: float = 30.0, suffix: str = "") -> str:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            for line in list(self.lines):
                if text in line and line.endswith(suffix):
                    return line
            if self.proc.poll() is not None:
                self._t.join(1)
            time.sleep(0.05)
        raise AssertionError(f"no line containing {text!r}; output:\n" + "\n".join(self.lines))

    def pids(self, nodes=NODES) -> dict[str, int]:
        out = {}
        for m in nodes:
            line = self.wait_for(f"started {m} (pid ")
            out[m] = int(line.rsplit("pid ", 1)[1].rstrip(")"))
        return out


def alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    # a zombie still answers kill 0: check its state
    try:
        return Path(f"/proc/{pid}/stat").read_text().split()[2] != "Z"
    except FileNotFoundError:
        return False


@pytest.mark.parametrize("executor", ["events", "single_threaded"])  # ros.node.executor
def test_launch_prefixes_output_and_stops_all_nodes_on_sigint_within_5s(tmp_path: Path, executor) -> None:
    la = Launch(tmp_path, executor=executor)
    pids = la.pids()
    for m in NODES:  # each node's own log line, prefixed with its module
        la.wait_for(f"[{m}] [INFO]", suffix="]: ready")
    assert all(alive(p) for p in pids.values())
    t0 = time.monotonic()
    la.proc.send_signal(signal.SIGINT)
    rc = la.proc.wait(timeout=10)
    elapsed = time.monotonic() - t0
    assert rc == 0 and elapsed < 5.0, (rc, elapsed, la.lines[-6:])
    assert not any(alive(p) for p in pids.values())
    la._t.join(2)
    stopped = [ln for ln in la.lines if ln.startswith("[launcher] stopped: ")][0]
    for m in NODES:
        assert f"{m} (0)" in stopped, "\n".join(la.lines)  # clean exit on SIGINT, no SIGTERM/SIGKILL


def test_a_dying_node_is_named_and_stops_the_rest_with_nonzero_exit(tmp_path: Path) -> None:
    light = NODES[:2]  # no torch import: a faster start
    la = Launch(tmp_path, nodes=light, cli=False)  # python -m avo_ros.launcher: same code
    pids = la.pids(light)
    for m in light:
        la.wait_for(f"[{m}] [INFO]", suffix="]: ready")
    os.kill(pids["avo_ros.sequencer"], signal.SIGKILL)
    rc = la.proc.wait(timeout=10)
    assert rc == 1
    la._t.join(2)
    assert "[launcher] node avo_ros.sequencer exited with code -9; stopping the others" in la.lines
    assert not any(alive(p) for p in pids.values())


def test_missing_node_module_fails_before_starting_anything(tmp_path: Path) -> None:
    la = Launch(tmp_path, nodes=["avo_ros.state_estimator", "hardware_bridge.no_such_driver"], cli=False)
    rc = la.proc.wait(timeout=30)
    la._t.join(2)
    assert rc == 2
    assert any("not installed: hardware_bridge.no_such_driver" in ln for ln in la.lines), la.lines
    assert not any("started" in ln for ln in la.lines)


STUCK_NODE = """
import signal
import time

from rclpy.node import Node

from avo_rclpy import run_node


class Stuck(Node):
    def destroy_node(self):  # a driver that never lets go of its device
        signal.signal(signal.SIGTERM, signal.SIG_IGN)
        while True:
            time.sleep(0.05)


if __name__ == "__main__":
    raise SystemExit(run_node(lambda cfg, args, ctx: Stuck("stuck", context=ctx), None, "stuck_node"))
"""


def test_a_node_that_will_not_stop_shows_where_it_hangs_and_is_killed(tmp_path: Path, monkeypatch) -> None:
    (tmp_path / "stuck_node.py").write_text(STUCK_NODE)
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join([str(tmp_path), os.environ.get("PYTHONPATH", "")]))
    la = Launch(tmp_path, nodes=["stuck_node"], cli=False)
    (pid,) = la.pids(["stuck_node"]).values()
    la.wait_for("[stuck_node] [INFO]", suffix="]: ready")
    la.proc.send_signal(signal.SIGINT)
    assert la.proc.wait(timeout=15) == 0
    la._t.join(2)
    out = "\n".join(la.lines)
    assert "stuck_node ignored SIGINT and SIGTERM; its threads' stacks, then SIGKILL" in out, out
    assert "in destroy_node" in out and "stuck_node.py" in out, out
    assert "stuck_node (-9)" in out and not alive(pid), out


def fastdds_shared_memory(pid: int) -> list[str]:
    """The Fast DDS shared-memory segments and ports process ``pid`` has mapped."""
    with open(f"/proc/{pid}/maps", encoding="utf-8") as f:
        return sorted({ln.split()[-1] for ln in f if "/dev/shm/fastrtps_" in ln})


def test_a_restart_policy_node_is_started_again_and_the_launch_goes_on(tmp_path: Path) -> None:
    light = NODES[:2]  # the estimator restarts (ros.launcher.on_exit), the sequencer stops all
    la = Launch(tmp_path, nodes=light, cli=False)
    pids = la.pids(light)
    la.wait_for("[launcher] network: ROS domain ")
    for m in light:
        la.wait_for(f"[{m}] [INFO]", suffix="]: ready")
    # ros.network.shared_memory false: the node killed below holds no shared-memory lock that the
    # others would wait on (with rmw's LOCALHOST mode each maps a Fast DDS segment and a port)
    (network,) = [ln for ln in la.lines if ln.startswith("[launcher] network:")]
    assert "UDPv4 only, no shared memory" in network, network
    for m in light:
        assert fastdds_shared_memory(pids[m]) == [], m
    os.kill(pids["avo_ros.state_estimator"], signal.SIGKILL)
    la.wait_for(
        "[launcher] node avo_ros.state_estimator exited with code -9; restarting it (on_exit: restart, 1 of 3"
    )
    end = time.monotonic() + 30
    while time.monotonic() < end:
        started = [ln for ln in la.lines if ln.startswith("[launcher] started avo_ros.state_estimator (pid ")]
        if len(started) == 2:
            break
        time.sleep(0.05)
    new_pid = int(started[-1].rsplit("pid ", 1)[1].rstrip(")"))
    assert new_pid != pids["avo_ros.state_estimator"] and la.proc.poll() is None
    assert alive(new_pid) and alive(pids["avo_ros.sequencer"])
    la.proc.send_signal(signal.SIGINT)
    assert la.proc.wait(timeout=10) == 0
    assert not alive(new_pid) and not alive(pids["avo_ros.sequencer"])


def test_a_node_restarted_past_the_limit_stops_the_launch(tmp_path: Path) -> None:
    (tmp_path / "crash_node.py").write_text("raise SystemExit(3)\n")
    params = tmp_path / "params.yaml"
    params.write_text(
        yaml.safe_dump(
            {
                "ros": {
                    "launcher": {
                        "targets": {"sim": {"nodes": ["crash_node"]}},
                        "default_on_exit": "restart",
                        "restart_limit": 2,
                        "restart_delay_s": 0.0,
                    }
                }
            }
        )
    )
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(tmp_path), os.environ.get("PYTHONPATH", "")]))
    out = subprocess.run(
        [sys.executable, "-m", "avo_ros.launcher", "sim", "--params", str(params)],
        capture_output=True,
        text=True,
        timeout=60,
        env=env,
    )
    assert out.returncode == 1, out.stdout + out.stderr
    assert out.stdout.count("[launcher] started crash_node") == 3, out.stdout
    assert (
        "node crash_node exited with code 3, restarted 2 times within 60 s (ros.launcher.restart_limit); "
        "stopping the others" in out.stdout
    )


def test_a_bad_exit_policy_is_named(tmp_path: Path) -> None:
    params = tmp_path / "params.yaml"
    params.write_text(yaml.safe_dump({"ros": {"launcher": {"on_exit": {"avo_ros.sequencer": "reboot"}}}}))
    out = subprocess.run(
        [sys.executable, "-m", "avo_ros.launcher", "sim", "--params", str(params)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.returncode == 2 and not out.stdout
    assert "'ros.launcher.on_exit.avo_ros.sequencer' must be 'restart' or 'stop_all'" in out.stderr
    assert str(params) in out.stderr


@pytest.mark.parametrize(
    "env", [{"ROS_AUTOMATIC_DISCOVERY_RANGE": "SUBNET"}, {"ROS_STATIC_PEERS": "10.0.0.2"}]
)
def test_the_hardware_graph_refuses_discovery_beyond_this_machine_unless_allowed(env) -> None:
    from avo_ros.launcher import Launcher, LaunchError

    with pytest.MonkeyPatch.context() as mp:
        for k, v in env.items():
            mp.setenv(k, v)
        with pytest.raises(LaunchError, match="refusing to start the hardware graph with discovery beyond"):
            Launcher("hardware", emulate=True)
        launcher = Launcher("hardware", emulate=True, allow_network=True)  # asked for: it would start
        assert "discovery reaches other machines" in launcher.network
        sim = Launcher("sim")  # the sim graph has no hand to protect
        assert "discovery reaches other machines" in sim.network


@pytest.mark.parametrize("executor", ["events", "single_threaded"])
def test_nodes_stop_by_themselves_when_the_launcher_is_killed(tmp_path: Path, executor: str) -> None:
    light = NODES[:2]
    la = Launch(tmp_path, nodes=light, cli=False, executor=executor)
    pids = la.pids(light)
    for m in light:
        la.wait_for(f"[{m}] [INFO]", suffix="]: ready")
    la.proc.kill()  # SIGKILL: no stop sequence, nobody left to stop the nodes but themselves
    la.proc.wait(timeout=5)
    end = time.monotonic() + 10
    while any(alive(p) for p in pids.values()) and time.monotonic() < end:
        time.sleep(0.05)
    assert not any(alive(p) for p in pids.values()), "nodes outlived their launcher"


def test_a_launcher_whose_output_is_gone_still_stops_its_nodes(tmp_path: Path) -> None:
    light = NODES[:2]
    params = tmp_path / "params.yaml"
    params.write_text(yaml.safe_dump({"ros": {"launcher": {"targets": {"sim": {"nodes": light}}}}}))
    proc = subprocess.Popen(
        [sys.executable, "-m", "avo_ros.launcher", "sim", "--params", str(params)],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    pids, ready = [], 0
    for line in proc.stdout:  # this test is the only reader
        if line.startswith("[launcher] started "):
            pids.append(int(line.rsplit("pid ", 1)[1].strip().rstrip(")")))
        ready += line.rstrip().endswith("]: ready")
        if ready == len(light):
            break
    proc.stdout.close()  # its reader is gone (a closed terminal, a killed pipeline)
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(timeout=10) == 0
    assert len(pids) == 2 and not any(alive(p) for p in pids)


TOOL = """
import sys
from avo_ros.launcher import start_supervised

proc = start_supervised(["sim", "--params", sys.argv[1]])
print(f"launcher {proc.pid}", flush=True)
for line in proc.stdout:
    print(line, end="", flush=True)
"""


def test_a_graph_stops_when_the_tool_that_started_it_is_killed(tmp_path: Path) -> None:
    # a bench or `avo demo` killed mid-run: its graph must not outlive it on the ROS domain
    light = NODES[:2]
    params = tmp_path / "params.yaml"
    params.write_text(yaml.safe_dump({"ros": {"launcher": {"targets": {"sim": {"nodes": light}}}}}))
    tool = subprocess.Popen(
        [sys.executable, "-c", TOOL, str(params)], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True
    )
    pids, ready, lines = [], 0, []
    for line in tool.stdout:
        lines.append(line.rstrip())
        if line.startswith("launcher "):
            pids.append(int(line.split()[1]))
        if line.startswith("[launcher] started "):
            pids.append(int(line.rsplit("pid ", 1)[1].strip().rstrip(")")))
        ready += line.rstrip().endswith("]: ready")
        if ready == len(light):
            break
    assert len(pids) == 1 + len(light), "\n".join(lines)
    tool.kill()  # SIGKILL: no finally, no clean-up in the tool
    tool.wait(timeout=5)
    end = time.monotonic() + 20
    while any(alive(p) for p in pids) and time.monotonic() < end:
        time.sleep(0.05)
    assert not any(alive(p) for p in pids), "the launcher or its nodes outlived the tool"
