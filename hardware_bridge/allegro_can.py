"""Allegro V4 CAN driver node: the classic driver's topics around :class:`AllegroDriver`.

Publishes ``ros.topics.joint_states`` (``/allegroHand_0/joint_states``, sensor_msgs/JointState,
``joint_0.0..joint_15.0``, position / velocity / effort = commanded torque, one message per
control cycle: 333 Hz, best effort). Takes ``ros.topics.joint_cmd`` (JointState position targets
by name, optional velocities; checked and clipped or refused by the driver, reasons logged) and
``hardware.driver.lib_cmd_topic`` (std_msgs/String: ``home``, ``off``, ``pdControl``; ``avo hand``
sends them). The driver's status goes out on ``hardware.driver.diagnostics_topic``
(diagnostic_msgs/DiagnosticArray, one DiagnosticStatus named ``allegro_can``, reliable and
transient local): level OK with the servos on, WARN with a warning or the servos off by
``lib_cmd off`` (or not yet on), ERROR on a fault; key ``servos`` is ``on``, ``off``, ``starting``
(off while the start-up arm waits for steady position reports) or ``fault``,
``fault`` the latched reason; then the hand's report, temperatures, counters and pause statistics.
The state estimator and the sequencer read it (a hand whose servos are off is no valid state,
and no task starts on it).

``--emulate`` (or ``hardware.emulate: true``) runs the firmware emulator in this process on a
python-can ``virtual`` bus (a dry run with no hand); otherwise the bus is ``hardware.can``
(SocketCAN ``can0`` by default). On shutdown the servos are switched off (fingers go limp).

Run: ``python -m hardware_bridge.allegro_can --params FILE [--emulate]``.
"""

from __future__ import annotations

import argparse
import logging
import os
from collections.abc import Sequence
from typing import Any

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rclpy.context import Context
from sensor_msgs.msg import JointState
from std_msgs.msg import String

from avo_rclpy import GraphNode, exit_process, latched_qos, qos, run_node, to_time
from hardware_bridge.driver import AllegroDriver, DriverState
from hardware_bridge.emulator import HandEmulator
from hardware_bridge.joints import JOINT_NAMES
from hardware_bridge.loop_process import LoopProcess, open_bus
from hardware_bridge.rosnode import QueuedLog


class AllegroCanNode(GraphNode):
    """``AllegroCanNode(cfg, emulate=False)``: opens the bus, starts the driver (and emulator)."""

    def __init__(self, cfg: dict[str, Any], context: Context | None = None, emulate: bool = False) -> None:
        super().__init__("allegro_can", context=context)
        self._raise_priority(int(cfg["hardware"]["driver"]["nice"]))
        topics, depth = cfg["ros"]["topics"], cfg["ros"]["qos"]
        self.js_pub = self.create_publisher(
            JointState, topics["joint_states"], qos(depth["sensor_depth"], False)
        )
        self.create_subscription(
            JointState, topics["joint_cmd"], self._on_cmd, qos(depth["command_depth"], True)
        )
        self.create_subscription(
            String, cfg["hardware"]["driver"]["lib_cmd_topic"], self._on_lib_cmd, qos(10, True)
        )
        self._driver_log = QueuedLog(self)  # the loop thread never runs rclpy's logging itself
        self.emulator: HandEmulator | None = None
        self.driver: AllegroDriver | LoopProcess
        try:
            if cfg["hardware"]["driver"]["loop_process"]:
                # the loop (and the emulated hand) in a process without rclpy: hardware_bridge.loop_process
                self.driver = LoopProcess(cfg, emulate, self._publish, self._driver_log, self._loop_exited)
                where = self.driver.where
            else:
                self.emulator = HandEmulator(cfg, interface="virtual").start() if emulate else None
                self.driver = self._inline_driver(cfg, emulate)
                where = "the in-process emulator" if emulate else f"{cfg['hardware']['can']['channel']}"
        except Exception:
            if self.emulator is not None:
                self.emulator.stop()
            self._driver_log.close()
            raise
        drv = cfg["hardware"]["driver"]
        self.diag_pub = self.create_publisher(DiagnosticArray, drv["diagnostics_topic"], latched_qos(1))
        self._diag_every = 1.0 / float(drv["diagnostics_rate"])
        self._diag_last = -1e9
        self._diag_key: tuple = ()
        self.get_logger().info(f"Allegro V4 driver on {where}")
        if isinstance(self.driver, AllegroDriver):
            self.driver.start()
        self.create_timer(float(drv["diagnostics_check_s"]), self._diagnostics)

    def _inline_driver(self, cfg: dict[str, Any], emulate: bool) -> AllegroDriver:
        bus = open_bus(cfg, emulate)
        try:
            return AllegroDriver(cfg, bus=bus, on_cycle=self._publish, log=self._driver_log, owns_bus=True)
        except Exception:
            bus.shutdown()
            raise

    def _loop_exited(self, code: int | None) -> None:
        """The loop process ended by itself (a crash, a kill): nothing drives the hand any more."""
        self._driver_log(
            logging.ERROR,
            f"[fault] the CAN loop process exited with code {code}: the hand is not driven; stopping",
        )
        self._driver_log.close()
        exit_process(1)  # the launcher names the driver and applies its policy

    def _raise_priority(self, nice: int) -> None:
        """``hardware.driver.nice`` for this thread and the threads started after it (the driver's
        loop, the emulator's, the garbage collector): Linux nice values are per thread."""
        if nice == 0:
            return
        try:
            now = os.nice(0)
            if now > nice:
                os.nice(nice - now)
            self.get_logger().info(f"driver threads at nice {os.nice(0)} (hardware.driver.nice)")
        except (OSError, AttributeError) as exc:
            self.get_logger().warning(
                f"cannot set nice {nice} ({exc}): the driver runs at normal priority; allow it with "
                "CAP_SYS_NICE or a limits.conf `nice` entry, or set hardware.driver.nice: 0"
            )

    def _diagnostics(self) -> None:
        try:
            key = self.driver.status_key()
        except (ConnectionError, TimeoutError) as exc:  # the loop process is gone (its exit stops us) or slow
            self._driver_log(logging.WARNING, f"[diagnostics] {exc}")
            return
        now = self.get_clock().now()
        t = now.nanoseconds * 1e-9
        if key == self._diag_key and t - self._diag_last < self._diag_every:
            return
        self._diag_key, self._diag_last = key, t
        try:
            st = self.driver.status()
        except (ConnectionError, TimeoutError) as exc:
            self._driver_log(logging.WARNING, f"[diagnostics] {exc}")
            return
        if self.emulator is not None:  # a low rate: the driver's or its emulated hand's (stalls)?
            em = self.emulator
            st["emulator"] = {
                "position_sets_sent": em.position_sets_sent,
                "position_stalls": em.position_stalls,
            }
        self.diag_pub.publish(diagnostic_array(st, now.to_msg()))

    def _publish(self, s: DriverState) -> None:
        if not self.context.ok():  # shutting down: the driver thread outlives the context briefly
            return
        msg = JointState()
        msg.header.stamp = to_time(s.stamp)
        msg.name = list(JOINT_NAMES)
        msg.position = s.q.tolist()
        msg.velocity = s.v.tolist()
        msg.effort = s.effort.tolist()
        try:
            self.js_pub.publish(msg)
        except Exception:  # rclpy's RCLError "context is invalid": the shutdown began after the check
            if self.context.ok():
                raise

    def _on_cmd(self, msg: JointState) -> None:
        try:
            self.driver.command(list(msg.name), list(msg.position), list(msg.velocity), list(msg.effort))
        except (ConnectionError, TimeoutError) as exc:
            self._driver_log(logging.WARNING, f"[refuse] joint_cmd not delivered: {exc}")

    def _on_lib_cmd(self, msg: String) -> None:
        try:
            res = self.driver.lib_cmd(msg.data)
        except (ConnectionError, TimeoutError) as exc:
            self._driver_log(logging.WARNING, f"[lib_cmd] {msg.data!r} not delivered: {exc}")
            return
        if res.accepted:
            self.get_logger().info(f"lib_cmd {msg.data!r}: {res.message}")

    def destroy_node(self) -> None:
        self.driver.stop()
        self._driver_log.close()
        if self.emulator is not None:
            self.emulator.stop()
        super().destroy_node()


def diagnostic_array(st: dict[str, Any], stamp: Any) -> DiagnosticArray:
    """The driver's :meth:`~hardware_bridge.driver.AllegroDriver.status` as a DiagnosticArray."""
    if st["servos"] == "fault":
        level, message = DiagnosticStatus.ERROR, f"servos off, fault: {st['fault']}"
    elif st["servos"] == "off":
        level, message = DiagnosticStatus.WARN, "servos off"
    elif st["servos"] == "starting":
        level, message = DiagnosticStatus.WARN, "servos on once the position reports are steady"
    elif st["warnings"]:
        level, message = DiagnosticStatus.WARN, "; ".join(st["warnings"].values())
    else:
        level, message = DiagnosticStatus.OK, "servos on"
    values: dict[str, Any] = {"servos": st["servos"], "fault": st["fault"]}
    values.update({f"hand.{k}": v for k, v in st.get("hand", {}).items()})
    values["serial"] = st["serial"]
    values["warnings"] = "; ".join(st["warnings"].values())
    for k in (
        "cycles",
        "late_cycles",
        "dropouts",
        "bad_frames",
        "bus_errors",
        "lib_cmd_count",
        "lib_cmd_result",
    ):
        values[k] = st[k]
    values["beyond_limits"] = ", ".join(f"{n} {q:.3f}" for n, q in st["beyond_limits"].items())
    temps = st["temperatures_c"]
    for i, name in enumerate(JOINT_NAMES):
        values[f"temperature_c.{name}"] = "" if temps[i] != temps[i] else f"{temps[i]:.0f}"
    for group in ("cycle_gap", "loop_gap"):
        for k, v in st[group].items():
            values[f"{group}.{k}"] = f"{v:.2f}"
    values.update({f"emulator.{k}": v for k, v in st.get("emulator", {}).items()})
    status = DiagnosticStatus(level=level, name="allegro_can", message=message, hardware_id="allegro_v4")
    status.values = [KeyValue(key=k, value=f"{v}") for k, v in values.items()]
    arr = DiagnosticArray(status=[status])
    arr.header.stamp = stamp
    return arr


def _args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--emulate", action="store_true", help="drive the in-process firmware emulator")


def main(argv: Sequence[str] | None = None) -> int:
    return run_node(
        lambda cfg, args, ctx: AllegroCanNode(
            cfg, context=ctx, emulate=args.emulate or bool(cfg["hardware"]["emulate"])
        ),
        argv,
        "hardware_bridge.allegro_can",
        _args,
    )


if __name__ == "__main__":
    exit_process(main())
