"""`avo can-check` and `avo hand-emulator` do their job against real (emulated) hands."""

from __future__ import annotations

import os
import random
import shutil
import subprocess
import sys
import uuid

import pytest

from avo_core.cli import main as avo
from tests.hardware.conftest import wait_for


def test_can_check_on_the_emulator_passes(capsys):
    # The default 2 s window: a 0.5 s one failed in a loaded CI run when one 25 ms scheduling stall
    # of the emulator's thread took the measured rate 6 % below the period's. A window in which the
    # emulator itself stalled measures this machine, and the check says so: only then run it again.
    for _ in range(3):
        rc = avo(["can-check", "--emulate"])
        out = capsys.readouterr().out
        if rc == 0 or "in-process emulator was not scheduled" not in out:
            break
    assert rc == 0, out
    assert "serial: AH4R0001" in out and "hand: right" in out and out.strip().endswith("OK")


def test_can_check_names_a_stall_of_the_emulator_as_this_machines(capsys, monkeypatch):
    # A real stall: a thread holds the emulator's lock for 150 ms of a 0.6 s window, as a machine
    # that does not schedule the emulator's thread would.
    import threading
    import time

    from hardware_bridge.emulator import HandEmulator

    start = HandEmulator.start

    def start_then_stall(self):
        start(self)

        def hold() -> None:
            time.sleep(0.25)  # into the measuring window, after the set-period request
            with self._lock:
                time.sleep(0.15)

        threading.Thread(target=hold, daemon=True).start()
        return self

    monkeypatch.setattr(HandEmulator, "start", start_then_stall)
    assert avo(["can-check", "--emulate", "--duration", "0.6"]) == 1
    out = capsys.readouterr().out
    assert "PROBLEM: position reports at" in out
    assert "in-process emulator was not scheduled for over 5 periods" in out and "time(s)" in out


def test_can_check_on_an_empty_bus_fails_and_says_why(capsys):
    channel = f"empty-{uuid.uuid4().hex}"
    assert avo(["can-check", "--interface", "virtual", "--channel", channel, "--duration", "0.2"]) == 1
    out = capsys.readouterr().out
    assert f"no hand on {channel}" in out and "powered" in out and "device_id" in out
    assert "no periodic position reports" in out


def test_can_check_names_a_bitrate_mismatch_from_bus_errors(capsys):
    # A controller at the wrong bitrate sees only error frames (python-can's socketcan delivers them).
    import threading

    import can

    channel = f"errors-{uuid.uuid4().hex}"
    noise = can.Bus(interface="virtual", channel=channel)
    stop = threading.Event()

    def errors() -> None:
        while not stop.wait(0.005):
            noise.send(can.Message(is_error_frame=True, arbitration_id=0x20000004, dlc=8))

    t = threading.Thread(target=errors, daemon=True)
    t.start()
    try:
        assert avo(["can-check", "--interface", "virtual", "--channel", channel, "--duration", "0.2"]) == 1
    finally:
        stop.set()
        t.join()
        noise.shutdown()
    out = capsys.readouterr().out
    assert "bus error frames and no V4 frame" in out and "bitrate" in out
    assert f"ip link set {channel} type can bitrate 1000000" in out and "no hand on" not in out


def test_can_check_names_a_link_it_cannot_send_on(capsys):
    import can

    from avo_core.config import load_config
    from hardware_bridge.bus_check import check_bus

    class DownBus(can.BusABC):  # what socketcan does on a link that is down: ENETDOWN on send
        def __init__(self) -> None:
            super().__init__(channel="can7")

        def send(self, msg, timeout=None):
            raise can.CanOperationError("Failed to transmit: [Errno 100] Network is down")

        def _recv_internal(self, timeout):
            return None, False

    rep = check_bus(DownBus(), load_config(), 0.1, channel="can7")
    assert not rep.ok and len(rep.problems) == 1
    assert "cannot send on can7" in rep.problems[0] and "Network is down" in rep.problems[0]
    assert "sudo ip link set can7 type can bitrate 1000000; sudo ip link set can7 up" in rep.problems[0]


def _ip_json(flags, bitrate=1000000, state="ERROR-ACTIVE", kind="can"):
    import json

    data = {"state": state, "bittiming": {"bitrate": bitrate, "sample_point": "0.875"}}
    return json.dumps(
        [{"ifname": "can0", "flags": flags, "linkinfo": {"info_kind": kind, "info_data": data}}]
    )


def test_link_problems_from_ip_link_show():
    from hardware_bridge.bus_check import link_problems

    fix = "sudo ip link set can0 type can bitrate 1000000; sudo ip link set can0 up"
    assert link_problems(_ip_json(["NOARP", "UP", "LOWER_UP"]), "can0", 1000000) == []
    (down,) = link_problems(_ip_json(["NOARP"]), "can0", 1000000)
    assert "link can0 is down" in down and fix in down
    (slow,) = link_problems(_ip_json(["NOARP", "UP", "LOWER_UP"], bitrate=500000), "can0", 1000000)
    assert "runs at 500000 bit/s" in slow and fix in slow
    (off,) = link_problems(_ip_json(["NOARP", "UP", "LOWER_UP"], state="BUS-OFF"), "can0", 1000000)
    assert "BUS-OFF" in off and "termination" in off
    (missing,) = link_problems("", "can0", 1000000)
    assert "no network interface can0" in missing and "hardware.can.channel" in missing
    (eth,) = link_problems(_ip_json(["UP"], kind="veth"), "can0", 1000000)
    assert "not a CAN interface" in eth
    assert link_problems(None, "can0", 1000000) == []  # no `ip` on this machine: the bus tells


@pytest.mark.skipif(shutil.which("ip") is None, reason="needs iproute2's `ip` to read the link")
def test_can_check_on_socketcan_names_a_missing_interface(capsys):
    assert avo(["can-check", "--interface", "socketcan", "--channel", "nocan9", "--duration", "0.1"]) == 1
    out = capsys.readouterr().out
    assert "no network interface nocan9" in out and "ip link set nocan9 up" in out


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
