"""`avo task start|abort|status`: a launched sim graph driven from the command line to FINISHED;
refusals print the sequencer's reason; with no graph, the service waited for and how long."""

from __future__ import annotations

import os
import re
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from avo_core.config import load_config
from avo_ros.sequencer import SequencerNode
from tests.params import tiny_graph
from tests.ros.conftest import launched_sim

pytestmark = pytest.mark.ros


def _avo(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "avo_core.cli", *args], capture_output=True, text=True, timeout=timeout
    )


def test_no_graph_names_the_service_and_the_wait(capsys) -> None:
    from avo_core.cli import main

    for sub in ("start", "status", "abort"):
        t0 = time.monotonic()
        assert main(["task", sub, "--timeout", "1.5"]) == 1
        waited = time.monotonic() - t0
        err = capsys.readouterr().err
        service = "/avo/task/abort" if sub == "abort" else "/avo/task/start"
        assert f"avo task {sub}: no service {service} (std_srvs/srv/Trigger" in err, err
        m = re.search(r"after waiting ([\d.]+) s", err)
        assert m and 1.5 <= float(m.group(1)) <= waited, err
        assert "avo launch sim" in err and "ROS_DOMAIN_ID" in err


def _in_background(graph, argv: list[str]) -> subprocess.CompletedProcess:
    """Run `avo ARGV` as a process while this test's graph spins (the sequencer lives in it)."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "avo_core.cli", *argv],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    done = threading.Event()
    result: list[tuple[str, str]] = []

    def collect() -> None:
        result.append(proc.communicate(timeout=60))
        done.set()

    threading.Thread(target=collect, daemon=True).start()
    assert graph.spin_until(done.is_set, timeout=60), argv
    out, err = result[0]
    return subprocess.CompletedProcess(argv, proc.returncode, out, err)


def test_refusals_print_the_sequencer_s_reason(graph) -> None:
    # a sequencer with no state: the start is refused with its reason, the abort too (no task)
    graph.add(SequencerNode(load_config(), context=graph.context))
    r = _in_background(graph, ["task", "start"])
    assert r.returncode == 1, r
    assert "avo task start: the sequencer refused: cannot start: no valid state within 1.0 s" in r.stderr
    assert "no /avo/state received" in r.stderr
    r = _in_background(graph, ["task", "abort"])
    assert r.returncode == 1 and "the sequencer refused: no task is running" in r.stderr, r
    r = _in_background(graph, ["task", "status"])
    assert r.returncode == 0, r
    assert "sequencer:    IDLE: no task has run since the graph started" in r.stdout, r.stdout
    assert "state:        no /avo/state received" in r.stdout, r.stdout


# One CSVTO iteration per solve, two particles and 0.3 s actions (as test_demo): the whole task in
# about a minute. Such plans can tip the screwdriver, so the sequencer's drop abort is off.
TINY = tiny_graph()


@pytest.mark.slow
def test_launch_sim_then_task_start_runs_a_task_to_finished(tmp_path: Path) -> None:
    params = tmp_path / "tiny.yaml"
    params.write_text(TINY, encoding="utf-8")
    with launched_sim(params) as (proc, lines):
        # the graph is up once the state is valid: status says IDLE and valid
        deadline = time.monotonic() + 180
        while True:
            st = _avo("task", "status", "--params", str(params), "--timeout", "30")
            if st.returncode == 0 and "state:        valid" in st.stdout:
                break
            assert proc.poll() is None, "\n".join(lines[-30:])
            assert time.monotonic() < deadline, st.stdout + st.stderr + "\n".join(lines[-30:])
            time.sleep(1.0)
        assert "IDLE" in st.stdout and "contact mode: none published" in st.stdout, st.stdout

        follow = subprocess.Popen(
            [sys.executable, "-m", "avo_core.cli", "task", "start", "--follow", "--params", str(params)],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env={**os.environ, "PYTHONUNBUFFERED": "1"},
        )
        out_lines: list[str] = []
        reader = threading.Thread(
            target=lambda: [out_lines.append(ln.rstrip()) for ln in follow.stdout], daemon=True
        )
        reader.start()
        try:
            deadline = time.monotonic() + 60
            while not any(ln.startswith("avo task start: started") for ln in out_lines):
                assert follow.poll() is None, (out_lines, follow.stderr.read())
                assert time.monotonic() < deadline, out_lines
                time.sleep(0.2)
            # while it runs: a second start is refused with the sequencer's reason; status says RUNNING
            again = _avo("task", "start", "--params", str(params))
            assert again.returncode == 1, again
            assert "the sequencer refused: cannot start: a task is already running" in again.stderr
            st = _avo("task", "status", "--params", str(params))
            assert st.returncode == 0 and re.search(r"^sequencer: +(RUNNING|FINISHED)", st.stdout, re.M), (
                st.stdout
            )
            code = follow.wait(timeout=600)
            reader.join(5)
        finally:
            if follow.poll() is None:
                follow.kill()
                follow.wait()
        text = "\n".join(out_lines)
        assert code == 0, text + follow.stderr.read() + "\n".join(lines[-30:])
        assert text.rstrip().splitlines()[-1].startswith("avo task start: FINISHED"), text
        assert re.search(r"STARTED +pregrasp\[0\]", text) and re.search(r"FINISHED +turn\[2\]", text), text
        assert len(re.findall(r"^  planner: (pregrasp|regrasp|turn) step \d+: solve", text, re.M)) == 25, text

        st = _avo("task", "status", "--params", str(params))
        assert st.returncode == 0, st
        s = st.stdout
        assert re.search(r"^sequencer: +FINISHED", s, re.M), s
        assert re.search(
            r"^contact mode: turn\[2\] step \d+ of \d+: index in contact, middle in contact", s, re.M
        ), s
        assert re.search(r"^  +[\d.]+ s +FINISHED +turn\[2\]", s, re.M), s
        assert re.search(r"^planner: +turn step \d+: solve [\d.]+ s, 1 iterations", s, re.M), s
