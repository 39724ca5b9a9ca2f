"""Vicon adapter: a lab's mocap bridge -> ``ros.topics.mocap`` in the world frame, bad samples out.

Sources (``hardware.vicon.source``): ``transform`` = ethz-asl vicon_bridge
(geometry_msgs/TransformStamped), ``pose`` = OPT4SMART ros2-vicon-receiver
(geometry_msgs/PoseStamped), on ``hardware.vicon.source_topic``.

Each sample: reject a quaternion that is not finite or whose norm is not 1 within
``quat_norm_tolerance`` (the receiver's all-zero "occluded" pose included), or a position that
is not finite; renormalise; apply the mocap -> world calibration (``p_w = R p_m + t``,
``q_w = q_cal * q_m``); reject a jump of more than ``jump_distance`` / ``jump_angle`` from the
last good sample unless that one is older than ``stale_age`` (then re-anchor). Good samples go
out as geometry_msgs/TransformStamped (``frame_id`` -> ``child_frame_id``). Their stamp
(``hardware.vicon.stamp``): ``source`` keeps the bridge's (the ethz bridge stamps "now minus the
Vicon-reported latency") when it is sane, i.e. at most ``stamp_max_age`` before and
``stamp_max_future`` after the receive time; otherwise, and with ``receive``, the receiving clock
(counted as ``stamp_fallbacks``, logged when an episode starts). Ages (staleness, jumps) are
always measured on the receiving clock. The age of the last good sample and the rejection
counts go out on ``hardware.vicon.diagnostics_topic`` (diagnostic_msgs/DiagnosticArray; level
STALE past ``stale_age``).

``--emulate`` (or ``hardware.emulate: true``) also publishes a steady upright screwdriver at
``scene.screwdriver.pivot_pos`` on the source topic, as the configured bridge would (a dry run
without a Vicon), and serves ``ros.faults.emulator_fault_service`` (avo_msgs/srv/InjectFault, as
the sim's ``/sim/fault``; ``avo faults --graph hardware``): fault ``mocap`` silences the emulated
Vicon for ``duration_s`` seconds of this node's clock (at most ``ros.faults.emulator_max_fault_s``),
then it publishes again. The adapter itself is untouched: it sees the bridge go quiet.

Run: ``python -m hardware_bridge.vicon_adapter --params FILE [--emulate]``.
"""

from __future__ import annotations

import argparse
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from avo_msgs.srv import InjectFault
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import PoseStamped, TransformStamped
from rclpy.context import Context

from avo_core.objects.rotations_np import quat_angle, quat_conjugate, quat_multiply, quat_rotate
from avo_rclpy import GraphNode, exit_process, qos, run_node, to_time


@dataclass
class Verdict:
    ok: bool
    reason: str
    position: np.ndarray | None = None  # (3,) world
    quat: np.ndarray | None = None  # (4,) world, unit, xyzw


class MocapFilter:
    """Validation, calibration and jump rejection of mocap samples (no ROS)."""

    def __init__(self, vicon: dict[str, Any]) -> None:
        self.t_cal = np.asarray(vicon["mocap_to_world_xyz"], dtype=np.float64)
        q = np.asarray(vicon["mocap_to_world_quat"], dtype=np.float64)
        if self.t_cal.shape != (3,) or q.shape != (4,) or abs(np.linalg.norm(q) - 1.0) > 1e-6:
            raise ValueError(
                "hardware.vicon.mocap_to_world_xyz needs 3 values and mocap_to_world_quat a unit "
                f"quaternion (x, y, z, w); got {vicon['mocap_to_world_xyz']}, {vicon['mocap_to_world_quat']}"
            )
        self.q_cal = q
        self.tol = float(vicon["quat_norm_tolerance"])
        self.jump_distance = float(vicon["jump_distance"])
        self.jump_angle = float(vicon["jump_angle"])
        self.stale_age = float(vicon["stale_age"])
        self.last: tuple[float, np.ndarray, np.ndarray] | None = None  # t, p, q of the last good sample
        self.accepted = 0
        self.rejected: dict[str, int] = {"quaternion": 0, "position": 0, "jump": 0}

    def to_world(self, p: np.ndarray, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return quat_rotate(self.q_cal, p) + self.t_cal, quat_multiply(self.q_cal, q)

    def to_mocap(self, p: np.ndarray, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        inv = quat_conjugate(self.q_cal)
        return quat_rotate(inv, p - self.t_cal), quat_multiply(inv, q)

    def age(self, now: float) -> float:
        """Seconds since the last good sample (inf before the first)."""
        return math.inf if self.last is None else now - self.last[0]

    def __call__(self, p_mocap: Sequence[float], q_mocap: Sequence[float], now: float) -> Verdict:
        p = np.asarray(p_mocap, dtype=np.float64)
        q = np.asarray(q_mocap, dtype=np.float64)
        norm = float(np.linalg.norm(q)) if np.all(np.isfinite(q)) else math.nan
        if not abs(norm - 1.0) <= self.tol:  # NaN compares false: rejected too
            self.rejected["quaternion"] += 1
            what = "zero (occluded)" if norm == 0.0 else f"norm {norm:.4g}"
            return Verdict(False, f"quaternion {q.tolist()} rejected: {what}, tolerance {self.tol}")
        if not np.all(np.isfinite(p)):
            self.rejected["position"] += 1
            return Verdict(False, f"position {p.tolist()} rejected: not finite")
        pw, qw = self.to_world(p, q / norm)
        if self.last is not None:
            t_last, p_last, q_last = self.last
            dist, ang = float(np.linalg.norm(pw - p_last)), quat_angle(qw, q_last)
            if (dist > self.jump_distance or ang > self.jump_angle) and now - t_last <= self.stale_age:
                self.rejected["jump"] += 1
                return Verdict(
                    False,
                    f"jump rejected: {dist:.3f} m / {ang:.3f} rad from the sample {now - t_last:.3f} s ago "
                    f"(limits {self.jump_distance} m / {self.jump_angle} rad)",
                )
        self.last = (now, pw, qw)
        self.accepted += 1
        return Verdict(True, "ok", pw, qw)


class ViconAdapterNode(GraphNode):
    def __init__(self, cfg: dict[str, Any], context: Context | None = None, emulate: bool = False) -> None:
        super().__init__("vicon_adapter", context=context)
        vc = cfg["hardware"]["vicon"]
        depth = cfg["ros"]["qos"]["sensor_depth"]
        self.out_topic = cfg["ros"]["topics"]["mocap"]
        self.source = vc["source"]
        if self.source not in ("transform", "pose"):
            raise ValueError(
                f"hardware.vicon.source is {self.source!r}; use transform (ethz) or pose (receiver)"
            )
        if vc["source_topic"] == self.out_topic:
            raise ValueError(
                f"hardware.vicon.source_topic equals the output topic {self.out_topic}; rename the "
                "Vicon subject or remap the bridge"
            )
        self.filter = MocapFilter(vc)
        if vc["stamp"] not in ("source", "receive"):
            raise ValueError(f"hardware.vicon.stamp is {vc['stamp']!r}; use source (the bridge's) or receive")
        self.keep_source_stamp = vc["stamp"] == "source"
        self.stamp_max_age = float(vc["stamp_max_age"])
        self.stamp_max_future = float(vc["stamp_max_future"])
        self.stamp_fallbacks = 0
        self._stamp_bad = False
        self.frame_id, self.child_frame_id = vc["frame_id"], vc["child_frame_id"]
        self.pub = self.create_publisher(TransformStamped, self.out_topic, qos(depth, False))
        self.diag_pub = self.create_publisher(DiagnosticArray, vc["diagnostics_topic"], qos(5, True))
        msg_type = TransformStamped if self.source == "transform" else PoseStamped
        self.create_subscription(msg_type, vc["source_topic"], self._on_sample, qos(depth, False))
        self.create_timer(1.0 / float(vc["diagnostics_rate"]), self._diagnostics)
        self.last_reason = ""
        self._n_logged = 0
        if emulate:
            self._emu_pub = self.create_publisher(msg_type, vc["source_topic"], qos(depth, False))
            pivot = np.asarray(cfg["scene"]["screwdriver"]["pivot_pos"], dtype=np.float64)
            self._emu_pose = self.filter.to_mocap(pivot, np.array([0.0, 0.0, 0.0, 1.0]))
            self.create_timer(1.0 / float(vc["emulator_rate"]), self._emulate)
            faults = cfg["ros"]["faults"]
            self._emu_silent_until = -math.inf
            self._emu_max_fault = float(faults["emulator_max_fault_s"])
            self.create_service(InjectFault, str(faults["emulator_fault_service"]), self._on_fault)

    def _now(self) -> float:
        return self.get_clock().now().nanoseconds * 1e-9

    def _on_sample(self, msg: TransformStamped | PoseStamped) -> None:
        if isinstance(msg, TransformStamped):
            t, r = msg.transform.translation, msg.transform.rotation
        else:
            t, r = msg.pose.position, msg.pose.orientation
        now = self._now()
        v = self.filter((t.x, t.y, t.z), (r.x, r.y, r.z, r.w), now)
        if not v.ok:
            self.last_reason = v.reason
            self._n_logged += 1
            if self._n_logged <= 10 or self._n_logged % 500 == 0:
                self.get_logger().warning(f"mocap sample dropped ({self._n_logged} so far): {v.reason}")
            return
        assert v.position is not None and v.quat is not None
        out = TransformStamped()
        out.header.stamp = self._stamp(msg.header.stamp, now)
        out.header.frame_id = self.frame_id
        out.child_frame_id = self.child_frame_id
        tr = out.transform
        tr.translation.x, tr.translation.y, tr.translation.z = (float(x) for x in v.position)
        tr.rotation.x, tr.rotation.y, tr.rotation.z, tr.rotation.w = (float(x) for x in v.quat)
        self.pub.publish(out)

    def _stamp(self, source: Any, now: float) -> Any:
        """The bridge's stamp when ``stamp: source`` and it is sane, else the receive time."""
        if not self.keep_source_stamp:
            return to_time(now)
        t = source.sec + 1e-9 * source.nanosec
        lag = now - t
        if -self.stamp_max_future <= lag <= self.stamp_max_age:
            if self._stamp_bad:
                self._stamp_bad = False
                self.get_logger().info("the bridge's stamps are sane again: kept")
            return source
        self.stamp_fallbacks += 1
        if not self._stamp_bad:
            self._stamp_bad = True
            what = "zero" if t == 0.0 else f"{lag:+.3f} s from the receive time"
            self.get_logger().warning(
                f"the bridge's stamp is {what} (allowed -{self.stamp_max_future} .. "
                f"+{self.stamp_max_age} s): publishing with the receive time until it is sane "
                "(hardware.vicon.stamp_max_age)"
            )
        return to_time(now)

    def _diagnostics(self) -> None:
        age = self.filter.age(self._now())
        stale = age > self.filter.stale_age
        st = DiagnosticStatus(
            level=DiagnosticStatus.STALE if stale else DiagnosticStatus.OK,
            name="vicon_adapter",
            message=f"no good mocap sample for {age:.2f} s" if stale else "ok",
            hardware_id=self.out_topic,
        )
        values = {
            "age_s": age,
            "accepted": self.filter.accepted,
            **self.filter.rejected,
            "stamp_fallbacks": self.stamp_fallbacks,
        }
        st.values = [KeyValue(key=k, value=f"{v}") for k, v in values.items()]
        arr = DiagnosticArray(status=[st])
        arr.header.stamp = to_time(self._now())
        self.diag_pub.publish(arr)

    def _on_fault(self, request: InjectFault.Request, response: InjectFault.Response) -> InjectFault.Response:
        """The emulated Vicon's fault hook: ``mocap`` silent for ``duration_s`` seconds."""
        fault, duration = str(request.fault), float(request.duration_s)
        if fault != "mocap":
            response.message = f"unknown fault '{fault}'; the emulated Vicon has one: mocap"
        elif not 0 < duration <= self._emu_max_fault:
            response.message = (
                f"fault duration {duration} s is outside (0, {self._emu_max_fault:g}] s "
                "(ros.faults.emulator_max_fault_s)"
            )
        else:
            now = self._now()
            self._emu_silent_until = now + duration
            response.success = True
            response.message = f"emulated Vicon silent for {duration:g} s, from {now:.3f} s"
        log = self.get_logger().warning
        log(f"fault {'injected' if response.success else 'refused'}: {response.message}")
        return response

    def _emulate(self) -> None:
        if self._now() < self._emu_silent_until:
            return
        p, q = self._emu_pose
        if self.source == "transform":
            msg = TransformStamped()
            msg.header.frame_id, msg.child_frame_id = "world", "vicon/screwdriver/screwdriver"
            a, b = msg.transform.translation, msg.transform.rotation
        else:
            msg = PoseStamped()
            msg.header.frame_id = "world"
            a, b = msg.pose.position, msg.pose.orientation
        msg.header.stamp = to_time(self._now())
        a.x, a.y, a.z = (float(x) for x in p)
        b.x, b.y, b.z, b.w = (float(x) for x in q)
        self._emu_pub.publish(msg)


def _args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--emulate", action="store_true", help="also publish a steady emulated Vicon pose")


def main(argv: Sequence[str] | None = None) -> int:
    return run_node(
        lambda cfg, args, ctx: ViconAdapterNode(
            cfg, context=ctx, emulate=args.emulate or bool(cfg["hardware"]["emulate"])
        ),
        argv,
        "hardware_bridge.vicon_adapter",
        _args,
    )


if __name__ == "__main__":
    exit_process(main())
