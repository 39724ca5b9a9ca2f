"""The CAN driver against the firmware emulator on a virtual bus: loop, PD, checks, faults."""

from __future__ import annotations

import time

import numpy as np
import pytest

from avo_core.config import load_config
from hardware_bridge.joints import joint_limits
from tests.hardware.conftest import wait_for

LOWER, UPPER = joint_limits()
SILENT_MS = load_config()["hardware"]["fault"]["silent_ms"]  # the shipped threshold


def test_loop_runs_at_333_hz_paced_by_the_hand(rig):
    drv, em = rig.driver, rig.emulator
    # The emulated hand paces the loop. When this process is not scheduled for more than 5 of
    # its periods, the emulator re-anchors its stream (a stall) and sent fewer sets in that
    # window: the driver can only be timed over a window in which the hand kept its rate.
    seen = []
    for _ in range(5):
        n0, sets0, stalls0 = drv.cycles, em.position_sets_sent, em.position_stalls
        wait_for(lambda n0=n0: drv.cycles - n0 >= 340, timeout=3.0, what="340 control cycles")
        cycles, sets = drv.cycles - n0, em.position_sets_sent - sets0
        t = np.array(drv.cycle_times)[-340:]
        rate = (len(t) - 1) / (t[-1] - t[0])
        seen.append(f"{rate:.1f} Hz ({em.position_stalls - stalls0} emulator stalls)")
        # one cycle per position set the hand sent, whether or not the hand kept its rate (up to
        # the few sets still queued on the bus at either end of the window)
        assert abs(cycles - sets) <= 5, f"{cycles} cycles for {sets} position sets"
        if em.position_stalls == stalls0:
            break
    else:
        pytest.fail(
            f"the emulated hand stalled in every window (loop rates {seen}): the machine is overloaded"
        )
    assert rate == pytest.approx(333.3, rel=0.05), f"loop rates {seen}"
    # each cycle sent one torque frame per finger
    assert rig.emulator.torque_frames >= 4 * 300
    assert drv.hand_info is not None and drv.hand_info.right_hand and drv.serial == "AH4R0001"
    assert rig.states[-1].mode == "enabled"


def test_pd_tracks_a_step_on_the_emulated_joint(rig):
    drv, em = rig.driver, rig.emulator
    q0 = drv.state().q
    target = q0.copy()
    target[[1, 5, 13]] += [0.2, -0.15, 0.1]
    res = drv.command([f"joint_{i}.0" for i in range(16)], target)
    assert res.accepted and res.clipped == [], res.message
    wait_for(lambda: np.max(np.abs(em.positions() - target)) < 0.01, timeout=2.0, what="joints at the target")
    # the published effort is the commanded torque pwm / 1200 and points toward the target at first
    peak = max((s.effort[1] for s in rig.states if s.cycle > 0), default=0.0)
    assert peak == pytest.approx(675 / 1200, rel=1e-6)  # 4000 * 0.2 = 800 counts, clamped at 675


def test_pwm_clamps_hold_on_the_wire(rig):
    drv, em = rig.driver, rig.emulator
    q = drv.state().q
    # 0.25 rad * 4000 = 1000 PWM counts wanted on every joint: more than every clamp
    step = np.where(q + 0.25 <= UPPER, 0.25, -0.25)
    assert drv.command([f"joint_{i}.0" for i in range(16)], q + step).accepted
    time.sleep(0.15)
    limit = np.asarray(rig.cfg["hardware"]["driver"]["pwm_limit"], dtype=float)
    np.testing.assert_array_equal(em.max_abs_pwm, limit)


def test_beyond_limit_and_too_big_a_step_are_clipped_and_logged(rig):
    drv = rig.driver
    q = drv.state().q
    res = drv.command(["joint_0.0", "joint_1.0"], [UPPER[0] + 1.0, q[1] + 0.6])
    assert res.accepted and set(res.clipped) == {"joint_0.0", "joint_1.0"}
    tgt = drv.state().target
    max_step = rig.cfg["hardware"]["command"]["max_step"]
    assert tgt[0] == pytest.approx(min(UPPER[0], q[0] + max_step))
    assert tgt[1] == pytest.approx(q[1] + max_step)
    (msg,) = rig.kinds("clip")
    assert "joint_0.0" in msg and "joint limits" in msg and "max_step" in msg


def test_refuse_policy_keeps_the_last_target(rig_factory):
    rig = rig_factory({"command": {"out_of_range": "refuse"}})
    before = rig.driver.state().target
    res = rig.driver.command(["joint_12.0"], [LOWER[12] - 0.1])
    assert not res.accepted and "joint_12.0" in res.message
    np.testing.assert_array_equal(rig.driver.state().target, before)


@pytest.mark.parametrize(
    ("names", "pos", "vel", "eff", "reason"),
    [
        (["joint_1.0", "thumb"], [0.5, 0.5], [], [], "unknown joint names"),
        (["joint_1.0"], [float("nan")], [], [], "NaN/inf"),
        (["joint_1.0"], [0.5], [float("inf")], [], "NaN/inf"),
        (["joint_1.0", "joint_1.0"], [0.5, 0.5], [], [], "repeated"),
        (["joint_1.0", "joint_2.0"], [0.5], [], [], "2 names but 1 positions"),
        (["joint_1.0"], [], [], [0.1], "effort-only"),
    ],
)
def test_bad_commands_are_refused_with_a_reason(rig, names, pos, vel, eff, reason):
    before = rig.driver.state().target
    res = rig.driver.command(names, pos, vel, eff)
    assert not res.accepted and reason in res.message
    assert any(reason in m for m in rig.kinds("refuse"))
    np.testing.assert_array_equal(rig.driver.state().target, before)


def test_watchdog_holds_the_last_target(rig_factory):
    rig = rig_factory({"command": {"watchdog_timeout": 0.1}})
    drv = rig.driver
    q = drv.state().q
    assert drv.command(["joint_5.0"], [q[5]], [0.5]).accepted  # moving target, 0.5 rad/s
    wait_for(lambda: rig.kinds("watchdog"), timeout=1.0, what="watchdog")
    held = drv.state().target[5]
    assert 0.02 < held - q[5] < 0.5 * 0.1 + 0.03  # moved for ~0.1 s, then stopped
    time.sleep(0.3)
    assert drv.state().target[5] == held
    assert abs(rig.emulator.positions()[5] - held) < 0.01
    assert drv.command(["joint_5.0"], [held]).accepted
    assert "resumed" in rig.kinds("watchdog")[-1]


def test_silent_bus_turns_servos_off_within_20_ms_of_the_threshold(rig_factory):
    rig = rig_factory({"fault": {"silent_ms": SILENT_MS}})
    drv, em = rig.driver, rig.emulator
    t0 = time.monotonic()
    em.set_silent(True)
    wait_for(lambda: drv.mode == "fault", timeout=1.0, what="fault")
    (t_fault, _, msg), *_ = [e for e in drv.events if e[1] == "fault"]
    took = t_fault - t0
    assert SILENT_MS / 1000 - 0.004 < took < SILENT_MS / 1000 + 0.020, f"reacted after {1000 * took:.1f} ms"
    assert "silent bus" in msg and "servos off" in msg
    wait_for(lambda: not em.servo_on, what="servo off frame at the hand")
    assert not drv.command(["joint_1.0"], [0.5]).accepted
    assert not drv.lib_cmd("pdControl").accepted  # still silent: no re-arm
    em.set_silent(False)
    wait_for(lambda: drv.lib_cmd("pdControl").accepted, timeout=1.0, what="re-arm")
    assert drv.mode == "enabled"
    wait_for(lambda: em.servo_on, what="servo on frame")


def test_silent_bus_with_hold_policy_keeps_servos_on(rig_factory):
    rig = rig_factory({"fault": {"on_silent": "hold", "silent_ms": SILENT_MS}})
    drv, em = rig.driver, rig.emulator
    em.set_silent(True)
    wait_for(lambda: rig.kinds("fault"), timeout=1.0, what="fault")
    assert "policy hold" in rig.kinds("fault")[0]
    time.sleep(0.05)
    assert drv.mode == "enabled" and em.servo_on
    em.set_silent(False)
    wait_for(lambda: any("back after" in m for m in rig.kinds("fault")), timeout=1.0, what="reports back")
    assert drv.command(["joint_1.0"], [drv.state().q[1]]).accepted


def test_dropped_and_late_frames_are_held_through(rig):
    drv, em = rig.driver, rig.emulator
    # (gaps well above late_ms = 6 ms, so that a loaded machine's report bursts cannot hide them)
    em.drop_frames(4, finger=1)  # four periods without finger 1: a 15 ms gap
    wait_for(lambda: rig.kinds("late"), timeout=1.0, what="late cycle after dropped frames")
    em.delay_frames(0.010, 3)  # three report instants sent 10 ms late: a 13 ms gap
    wait_for(lambda: len(rig.kinds("late")) >= 2, timeout=1.0, what="late cycle after delayed frames")
    n = drv.cycles
    time.sleep(0.05)
    assert drv.mode == "enabled" and not rig.kinds("fault") and drv.cycles > n
    assert drv.dropouts >= 2


def test_stuck_joint_is_relaxed_after_stalling_at_its_clamp(rig_factory):
    rig = rig_factory({"fault": {"stall_time": 0.2}})
    drv, em = rig.driver, rig.emulator
    em.stick_joint(9)
    q = drv.state().q
    assert drv.command(["joint_9.0", "joint_10.0"], [q[9] + 0.25, q[10] + 0.2]).accepted
    wait_for(lambda: rig.kinds("stall"), timeout=1.0, what="stall detection")
    msg = rig.kinds("stall")[0]
    assert "joint_9.0" in msg and "joint_10.0" not in msg
    st = drv.state()
    half = 0.5 * rig.cfg["hardware"]["driver"]["pwm_limit"][9]
    assert st.target[9] - st.q[9] == pytest.approx(half / 4000.0, abs=1e-3) and st.mode == "enabled"
    time.sleep(0.05)
    assert drv.state().effort[9] == pytest.approx(half / 1200.0, abs=0.01)  # pushes at half the clamp
    assert rig.emulator.pwm[9] == pytest.approx(half, abs=5)


def test_stuck_joint_with_servo_off_policy(rig_factory):
    rig = rig_factory({"fault": {"stall_time": 0.2, "on_stall": "servo_off"}})
    rig.emulator.stick_joint(1)
    q = rig.driver.state().q
    assert rig.driver.command(["joint_1.0"], [q[1] + 0.25]).accepted
    wait_for(lambda: rig.driver.mode == "fault", timeout=1.0, what="stall fault")
    assert "joint_1.0" in rig.driver.fault
    wait_for(lambda: not rig.emulator.servo_on, what="servo off frame")


FAST_INFO = {"driver": {"info_poll_s": 0.02}}  # hand info 50 times a second instead of once


def test_status_0x05_of_a_real_hand_keeps_the_servos_on(rig_factory):
    # The captured hand reports 0x05 (servo on + bit 2) in normal operation; the old driver read
    # bit 2 as a fault and switched the servos off at the first reply. 150 replies here.
    rig = rig_factory(FAST_INFO)
    drv, em = rig.driver, rig.emulator
    wait_for(lambda: em.servo_on, what="servo on at the hand")
    assert em.status() == 0x05
    time.sleep(3.0)
    assert drv.hand_info is not None and drv.hand_info.status == 0x05
    assert drv.mode == "enabled" and not rig.kinds("fault") and em.servo_on
    assert [on for _, on in em.servo_events] == [True]
    assert drv.status()["warnings"] == {}


@pytest.mark.slow
def test_status_0x05_keeps_the_servos_on_for_60_s_with_the_torque_stream_uninterrupted(rig):
    # The shipped info poll (one reply a second, each checked); the rig's lenient silent-bus
    # threshold (500 ms), as elsewhere: on this shared 2-core machine a pause of the whole process
    # beyond the shipped 150 ms was seen under load 15 (the stream then stops for the machine, not
    # for a status bit). The longest gap between torque frames is in the failure message.
    drv, em = rig.driver, rig.emulator
    wait_for(lambda: em.servo_on, what="servo on at the hand")
    # The frames counted before the cycles: frames of cycles up to c0 still on the bus then arrive
    # inside the window (a cycle's frames never reach the hand before the cycle is counted).
    t0, f0, c0, n0 = time.monotonic(), em.torque_frames, drv.cycles, drv.info_replies
    time.sleep(60.0)
    took = time.monotonic() - t0
    c1 = drv.cycles
    assert drv.mode == "enabled" and not rig.kinds("fault"), rig.kinds("fault")
    assert [on for _, on in em.servo_events] == [True] and em.servo_on
    assert drv.hand_info.status == 0x05 and drv.info_replies - n0 >= 55  # ~60 replies of 0x05
    t = np.array([x for x in em.torque_times if x >= t0])
    gaps = np.diff(t)
    # a torque frame per finger and cycle, all the time: the frames of cycles c0..c1 all arrive
    # (those of the last cycles may still be on the bus, or the emulator's reader not yet run)
    sent = 4 * (c1 - c0)
    wait_for(lambda: em.torque_frames - f0 >= sent - 8, timeout=2.0, what=f"{sent} torque frames")
    assert len(t) >= 0.9 * 333.3 * took, f"{len(t)} torque frames for finger 0 in {took:.1f} s"
    assert gaps.max() < 0.5, f"longest gap between torque frames {1000 * gaps.max():.1f} ms"
    print(f"60 s at 0x05: {len(t)} torque frames for finger 0, longest gap {1000 * gaps.max():.1f} ms")


def test_bit_1_joint_over_temperature_turns_servos_off(rig_factory):
    rig = rig_factory(FAST_INFO)
    # servos on first (bit 0 in the status): on a loaded machine the start-up arm can come after
    # the bits are set, and the status then reads 0x06
    wait_for(lambda: rig.emulator.servo_on, what="servo on at the hand")
    rig.emulator.set_status_bits(0x04 | 0x02)
    wait_for(lambda: rig.driver.mode == "fault", timeout=1.0, what="over-temperature fault")
    assert "0x07" in rig.driver.fault and "joint over temperature" in rig.driver.fault
    wait_for(lambda: not rig.emulator.servo_on, what="servo off frame")
    assert rig.driver.status()["servos"] == "fault"


@pytest.mark.parametrize(
    ("bit", "key"), [(0x08, "joint_communication_fault"), (0x10, "palm_over_temperature")]
)
def test_bits_3_and_4_warn_and_keep_the_servos_on(rig_factory, bit, key):
    rig = rig_factory(FAST_INFO)
    drv, em = rig.driver, rig.emulator
    wait_for(lambda: em.servo_on, what="servo on at the hand")
    em.set_status_bits(0x04 | bit)
    wait_for(lambda: f"0x{0x05 | bit:02x}" in drv.status()["warnings"].get(key, ""), timeout=1.0,
             what=f"{key} warning")  # fmt: skip
    time.sleep(0.3)  # 15 more replies with the bit set: logged once
    assert len([m for m in rig.kinds("status") if key.replace("_", " ") in m]) == 1
    assert drv.mode == "enabled" and em.servo_on and not rig.kinds("fault")
    em.set_status_bits(0x04)
    wait_for(lambda: key not in drv.status()["warnings"], timeout=1.0, what="warning cleared")
    assert any("cleared" in m for m in rig.kinds("status"))


def test_unknown_status_bits_are_logged_once_with_their_value(rig_factory):
    rig = rig_factory(FAST_INFO)
    wait_for(lambda: rig.emulator.servo_on, what="servo on at the hand")
    rig.emulator.set_status_bits(0x04 | 0x20 | 0x80)
    wait_for(lambda: rig.kinds("status"), timeout=1.0, what="unknown bits logged")
    time.sleep(0.3)
    (msg,) = rig.kinds("status")
    assert "0xa5" in msg and "unknown" in msg and "(0xa0)" in msg
    assert rig.driver.mode == "enabled" and rig.emulator.servo_on


def test_a_hand_reporting_its_servos_off_while_on_is_a_fault(rig_factory):
    rig = rig_factory(FAST_INFO)
    wait_for(lambda: rig.emulator.servo_on, what="servo on at the hand")
    with rig.emulator._lock:  # a hand reset: its servos are off, it still reports positions
        rig.emulator.servo_on = False
    wait_for(lambda: rig.driver.mode == "fault", timeout=1.5, what="servo state fault")
    assert "reports its servos off" in rig.driver.fault


def test_a_fault_before_start_up_keeps_the_servos_off_until_pdcontrol(rig_factory):
    rig = rig_factory(FAST_INFO, start_driver=False)
    drv, em = rig.driver, rig.emulator
    em.set_status_bits(0x04 | 0x02)  # the hand reports a fault before any complete position set
    em.drop_frames(60, finger=3)  # no complete set for 60 periods (180 ms)
    drv.start()
    wait_for(lambda: drv.mode == "fault", timeout=1.0, what="fault from the first hand info")
    em.set_status_bits(0x04)
    wait_for(lambda: drv.cycles > 100, timeout=3.0, what="position sets after the drop-out")
    time.sleep(0.2)
    # the old driver's start-up arm switched them on here, with the first complete set
    assert drv.mode == "fault" and not em.servo_on and True not in [on for _, on in em.servo_events]
    assert "servo_on" not in [k for k, _, _ in em.host_frames]
    assert drv.lib_cmd("pdControl").accepted and drv.mode == "enabled"
    wait_for(lambda: em.servo_on, what="servo on after pdControl")


def test_a_start_up_timeout_keeps_the_servos_off_when_reports_start(rig_factory):
    rig = rig_factory(start_driver=False)
    drv, em = rig.driver, rig.emulator
    em.set_silent(True)
    drv.start()
    wait_for(lambda: drv.mode == "fault", timeout=2.0, what="start-up timeout")
    em.set_silent(False)
    wait_for(lambda: drv.cycles > 50, timeout=2.0, what="reports after the timeout")
    time.sleep(0.1)
    assert (
        drv.mode == "fault"
        and "start-up" in drv.fault
        and not em.servo_on
        and True not in [on for _, on in em.servo_events]
    )
    assert drv.lib_cmd("home").accepted
    wait_for(lambda: em.servo_on, what="servo on after home")


def _zero_torque_before_each_servo_on(em) -> int:
    frames = list(em.host_frames)
    ons = [i for i, (k, _, _) in enumerate(frames) if k == "servo_on"]
    for i in ons:
        before = frames[i - 4 : i]
        assert [(k, f, v) for k, f, v in before] == [("torque", f, (0, 0, 0, 0)) for f in range(4)], before
    return len(ons)


def test_zero_torque_frames_precede_every_servo_on(rig):
    drv, em = rig.driver, rig.emulator
    q = drv.state().q
    assert drv.command(["joint_1.0"], [q[1] + 0.2]).accepted  # the hand now holds a torque
    time.sleep(0.05)
    assert drv.lib_cmd("off").accepted
    assert drv.lib_cmd("pdControl").accepted
    time.sleep(0.05)
    assert _zero_torque_before_each_servo_on(em) == 2  # start-up and pdControl


def test_joint_temperatures_warn_fault_and_refuse_pdcontrol_while_hot(rig_factory):
    rig = rig_factory({"driver": {"temperature_period_ms": 10}})
    drv, em = rig.driver, rig.emulator
    warn, off = (rig.cfg["hardware"]["fault"][k] for k in ("temperature_warn_c", "temperature_off_c"))
    wait_for(lambda: np.all(drv.status()["temperatures_c"] == 40), what="temperatures")
    temps = np.full(16, 40.0)
    temps[15] = 246  # the capture's thumb distal: a broken sensor
    temps[5] = warn + 1
    em.set_temperatures(temps)
    wait_for(lambda: len(drv.status()["warnings"]) == 2, timeout=1.0, what="two temperature warnings")
    assert "broken sensor" in drv.warnings["temperature joint_15.0"]
    assert drv.mode == "enabled"
    temps[5] = off + 1
    em.set_temperatures(temps)
    wait_for(lambda: drv.mode == "fault", timeout=1.0, what="over-temperature fault")
    assert "joint_5.0" in drv.fault
    res = drv.lib_cmd("pdControl")
    assert not res.accepted and "cool down" in res.message
    temps[5] = 40
    em.set_temperatures(temps)
    wait_for(lambda: "temperature joint_5.0" not in drv.status()["warnings"], timeout=1.0, what="cooled")
    assert drv.lib_cmd("pdControl").accepted


def test_bad_frames_are_counted_and_logged_once_per_id_with_their_bytes(rig):
    import can

    drv, em = rig.driver, rig.emulator
    short = can.Message(arbitration_id=0x084, is_extended_id=False, data=b"\x01\x02\x03")
    unknown = can.Message(arbitration_id=0x154, is_extended_id=False, data=b"\xde\xad")
    for _ in range(5):
        em.send_raw(short)
        em.send_raw(unknown)
    wait_for(lambda: drv.status()["bad_frames"] == 10, timeout=1.0, what="10 bad frames counted")
    msgs = rig.kinds("protocol")
    assert len(msgs) == 2, msgs
    assert any("0x084" in m and "084 [3] 01 02 03" in m for m in msgs)
    assert any("0x154" in m and "154 [2] DE AD" in m for m in msgs)
    n = drv.cycles
    wait_for(lambda: drv.cycles > n + 30, what="the loop going on")
    assert drv.mode == "enabled"


def test_measured_positions_beyond_the_limits_are_clipped_for_the_planner_without_a_jump(rig_factory):
    home = list(load_config()["hardware"]["driver"]["home"])
    home[12] = 0.232  # a real thumb joint 12, below the URDF's 0.263
    rig = rig_factory({"emulator": {"initial": home}})
    drv, em = rig.driver, rig.emulator
    time.sleep(0.3)
    st = rig.states[-1]
    assert st.q[12] == LOWER[12] and st.q_measured[12] == pytest.approx(0.232, abs=1e-4)
    assert drv.state().target[12] == pytest.approx(0.232, abs=1e-4)  # held where it is
    assert abs(em.positions()[12] - 0.232) < 2e-3  # no jump at servo on
    (msg,) = rig.kinds("limits")  # once, after ~100 cycles
    assert "joint_12.0" in msg and "0.232" in msg and "0.263" in msg
    assert drv.status()["beyond_limits"] == {"joint_12.0": pytest.approx(0.232, abs=1e-4)}


def test_lib_cmd_home_off_pdcontrol(rig):
    drv, em = rig.driver, rig.emulator
    home = np.asarray(rig.cfg["hardware"]["driver"]["home"])
    q = drv.state().q
    assert drv.command(["joint_0.0"], [q[0] + 0.2]).accepted
    wait_for(lambda: abs(em.positions()[0] - q[0] - 0.2) < 0.01, what="moved away from home")
    assert drv.lib_cmd("home").accepted
    wait_for(lambda: np.max(np.abs(em.positions() - home)) < 0.01, timeout=2.0, what="home")
    assert drv.lib_cmd("off").accepted and drv.mode == "off"
    wait_for(lambda: not em.servo_on, what="servo off frame")
    assert not drv.lib_cmd("grasp_3").accepted
    assert drv.lib_cmd("pdControl").accepted and drv.mode == "enabled"
    wait_for(lambda: em.servo_on, what="servo on frame")


def test_no_hand_at_start_up_is_a_fault(rig_factory):
    rig = rig_factory(start_driver=False)
    rig.emulator.set_silent(True)
    rig.driver.start()
    wait_for(lambda: rig.driver.mode == "fault", timeout=2.0, what="start-up fault")
    assert "start-up" in rig.driver.fault and not rig.emulator.servo_on  # never switched on


def _faults(rig) -> list[tuple[float, str, str]]:
    return [e for e in rig.driver.events if e[1] == "fault"]


def test_lost_interface_is_a_fault_within_20_ms(rig_factory):
    rig = rig_factory({"fault": {"silent_ms": SILENT_MS}})
    t0 = time.monotonic()
    rig.bus.shutdown()  # the driver's CAN interface disappears (adapter unplugged)
    wait_for(lambda: rig.driver.mode == "fault", timeout=1.0, what="fault")
    wait_for(lambda: any("CAN read failed" in m for _, _, m in _faults(rig)), timeout=1.0, what="cause")
    (t_fault, _, msg), *_ = _faults(rig)
    assert 0.0 < t_fault - t0 < 0.020 and "servos off" in msg
    # The read failure is the fault, or, where the driver's thread was still waiting in recv when
    # the interface went (seen on a loaded machine, 14 ms late), the silent bus is, and the read
    # failure follows.
    assert "CAN read failed" in msg or "silent bus" in msg, msg
    assert not rig.driver.lib_cmd("pdControl").accepted


def test_an_interface_lost_after_a_fault_is_still_named_once(rig_factory):
    rig = rig_factory({"fault": {"silent_ms": SILENT_MS}})
    rig.emulator.set_silent(True)
    wait_for(lambda: rig.driver.mode == "fault", timeout=1.0, what="silent-bus fault")
    rig.bus.shutdown()
    wait_for(lambda: len(_faults(rig)) == 2, timeout=1.0, what="the read failure named")
    time.sleep(0.05)  # some 25 failed reads more
    first, second = (m for _, _, m in _faults(rig))
    assert "silent bus" in first and "servos off" in first
    assert "CAN read failed" in second and "interface is gone" in second
    assert rig.driver.mode == "fault"


def test_config_cannot_raise_the_pwm_clamps_above_the_hands():
    import can

    from hardware_bridge.driver import AllegroDriver

    cfg = load_config(
        overrides={"hardware": {"driver": {"pwm_limit": [375, 675, 450, 285] * 3 + [525, 405, 270, 900]}}}
    )
    bus = can.Bus(interface="virtual", channel="clamp_ceiling_test")
    try:
        with pytest.raises(ValueError, match=r"pwm_limit above the hand's clamps .*joint_15\.0 900 > 270"):
            AllegroDriver(cfg, bus=bus)
    finally:
        bus.shutdown()
    lowered = load_config(overrides={"hardware": {"driver": {"pwm_limit": [100] * 16}}})
    bus = can.Bus(interface="virtual", channel="clamp_ceiling_test")
    try:
        AllegroDriver(lowered, bus=bus).stop()  # lowering is fine
    finally:
        bus.shutdown()


def test_the_status_says_starting_until_the_start_up_arm_then_on(rig_factory):
    # Before the start-up arm the servos are off by design, not by a fault: the status says so, so
    # the estimator and the sequencer do not tell the user to re-arm a hand that is about to arm.
    rig = rig_factory({"driver": {"startup_settle_s": 0.3}}, start_driver=False)
    drv = rig.driver
    assert drv.status()["servos"] == "starting"
    before = drv.status_key()
    drv.start()
    wait_for(lambda: drv.mode == "enabled", timeout=3.0, what="the start-up arm")
    assert drv.status()["servos"] == "on" and drv.status_key() != before
    assert drv.lib_cmd("off").accepted and drv.status()["servos"] == "off"  # a chosen off is "off"
