"""`avo can-check` and `avo hand-emulator` do their job against real (emulated) hands."""

from __future__ import annotations

import os
import random
import subprocess
import sys
import uuid

from avo_core.cli import main as avo
from tests.hardware.conftest import wait_for


def test_can_check_on_the_emulator_passes(capsys):
    assert avo(["can-check", "--emulate", "--duration", "0.5"]) == 0
    out = capsys.readouterr().out
    assert "serial: AH4R0001" in out and "hand: right" in out and out.strip().endswith("OK")


def test_can_check_on_an_empty_bus_fails_and_says_why(capsys):
    channel = f"empty-{uuid.uuid4().hex}"
    assert avo(["can-check", "--interface", "virtual", "--channel", channel, "--duration", "0.2"]) == 1
    out = capsys.readouterr().out
    assert "no answer to the hand-info request" in out and "no periodic position reports" in out


def test_can_check_refuses_to_touch_a_bus_with_a_running_driver(rig, capsys):
    assert avo(["can-check", "--interface", "virtual", "--channel", rig.channel, "--duration", "0.2"]) == 1
    assert "a driver is running" in capsys.readouterr().out
    assert rig.driver.mode == "enabled" and rig.emulator.period_ms[0] == 3  # untouched


def test_can_check_unopenable_bus_exits_2(capsys):
    assert avo(["can-check", "--interface", "no_such_interface", "--channel", "x"]) == 2
    assert "cannot open CAN" in capsys.readouterr().err


def test_hand_emulator_serves_another_process_over_udp_multicast(capsys):
    port = random.randint(20000, 60000)
    group = "239.74.163.2"
    cmd = [sys.executable, "-m", "avo_core.cli", "hand-emulator", "--interface", "udp_multicast",
           "--channel", group, "--port", str(port), "--duration", "30"]  # fmt: skip
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=os.environ)
    try:
        assert "Allegro V4 emulator on udp_multicast" in proc.stdout.readline()
        code = avo(["can-check", "--interface", "udp_multicast", "--channel", group, "--port", str(port),
                    "--duration", "1.0"])  # fmt: skip
        out = capsys.readouterr().out
        assert "serial: AH4R0001" in out, out
        # The rate over UDP between two loaded processes is not guaranteed +-5%: only identity here.
        assert code == 0 or "position reports at" in out, out
    finally:
        proc.terminate()
        wait_for(lambda: proc.poll() is not None, timeout=5.0, what="emulator exit")
    assert proc.returncode == 0
    assert "stopped after" in proc.stdout.read()
