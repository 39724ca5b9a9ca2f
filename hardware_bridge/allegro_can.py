"""Allegro V4 CAN driver node: the classic driver's topics around :class:`AllegroDriver`.

Publishes ``ros.topics.joint_states`` (``/allegroHand_0/joint_states``, sensor_msgs/JointState,
``joint_0.0..joint_15.0``, position / velocity / effort = commanded torque, one message per
control cycle: 333 Hz, best effort). Takes ``ros.topics.joint_cmd`` (JointState position targets
by name, optional velocities; checked and clipped or refused by the driver, reasons logged) and
``hardware.driver.lib_cmd_topic`` (std_msgs/String: ``home``, ``off``, ``pdControl``).

``--emulate`` (or ``hardware.emulate: true``) runs the firmware emulator in this process on a
python-can ``virtual`` bus (a dry run with no hand); otherwise the bus is ``hardware.can``
(SocketCAN ``can0`` by default). On shutdown the servos are switched off (fingers go limp).

Run: ``python -m hardware_bridge.allegro_can --params FILE [--emulate]``.
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from typing import Any

import can
from rclpy.context import Context
from rclpy.node import Node
from sensor_msgs.msg import JointState
from std_msgs.msg import String

from avo_rclpy import qos, run_node, to_time
from hardware_bridge.driver import AllegroDriver, DriverState
from hardware_bridge.emulator import HandEmulator
from hardware_bridge.joints import JOINT_NAMES
from hardware_bridge.rosnode import ros_logger


def open_bus(cfg: dict[str, Any], emulate: bool) -> can.BusABC:
    c = cfg["hardware"]["can"]
    if emulate:
        return can.Bus(interface="virtual", channel=cfg["hardware"]["emulator"]["channel"])
    try:
        return can.Bus(interface=c["interface"], channel=c["channel"], bitrate=int(c["bitrate"]))
    except (can.CanError, OSError, ValueError) as exc:
        raise OSError(
            f"cannot open CAN {c['interface']}:{c['channel']} ({exc}); check the cable and "
            "`ip link show`, set hardware.can.interface/channel, or run with --emulate"
        ) from None


class AllegroCanNode(Node):
    """``AllegroCanNode(cfg, emulate=False)``: opens the bus, starts the driver (and emulator)."""

    def __init__(self, cfg: dict[str, Any], context: Context | None = None, emulate: bool = False) -> None:
        super().__init__("allegro_can", context=context)
        topics, depth = cfg["ros"]["topics"], cfg["ros"]["qos"]
        self.emulator = HandEmulator(cfg, interface="virtual").start() if emulate else None
        self.js_pub = self.create_publisher(
            JointState, topics["joint_states"], qos(depth["sensor_depth"], False)
        )
        self.create_subscription(
            JointState, topics["joint_cmd"], self._on_cmd, qos(depth["command_depth"], True)
        )
        self.create_subscription(
            String, cfg["hardware"]["driver"]["lib_cmd_topic"], self._on_lib_cmd, qos(10, True)
        )
        try:
            bus = open_bus(cfg, emulate)
            try:
                self.driver = AllegroDriver(
                    cfg, bus=bus, on_cycle=self._publish, log=ros_logger(self), owns_bus=True
                )
            except Exception:
                bus.shutdown()
                raise
        except Exception:
            if self.emulator is not None:
                self.emulator.stop()
            raise
        self.driver.start()
        where = "the in-process emulator" if emulate else f"{cfg['hardware']['can']['channel']}"
        self.get_logger().info(f"Allegro V4 driver on {where}")

    def _publish(self, s: DriverState) -> None:
        if not self.context.ok():  # shutting down: the driver thread outlives the context briefly
            return
        msg = JointState()
        msg.header.stamp = to_time(s.stamp)
        msg.name = list(JOINT_NAMES)
        msg.position = s.q.tolist()
        msg.velocity = s.v.tolist()
        msg.effort = s.effort.tolist()
        self.js_pub.publish(msg)

    def _on_cmd(self, msg: JointState) -> None:
        self.driver.command(list(msg.name), list(msg.position), list(msg.velocity), list(msg.effort))

    def _on_lib_cmd(self, msg: String) -> None:
        res = self.driver.lib_cmd(msg.data)
        if res.accepted:
            self.get_logger().info(f"lib_cmd {msg.data!r}: {res.message}")

    def destroy_node(self) -> None:
        self.driver.stop()
        if self.emulator is not None:
            self.emulator.stop()
        super().destroy_node()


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
    raise SystemExit(main())
