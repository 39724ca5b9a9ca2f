"""The sim bridge node: the pybullet world behind the real hand driver's and Vicon's topics.

Publishes ``/allegroHand_0/joint_states`` (sensor_msgs/JointState, ``joint_0.0..joint_15.0``,
position / velocity / effort = commanded torque, ``sim.node.joint_states_rate`` Hz of sim
time, best effort), ``/vicon/screwdriver/screwdriver`` (geometry_msgs/TransformStamped,
``world`` -> ``vicon/screwdriver/screwdriver``, the screwdriver frame with its origin at the
pivot, with the configured rate, noise, latency and drop-outs, best effort) and ``/clock``
(``sim.node.clock_rate`` Hz of sim time). Takes ``/allegroHand_0/joint_cmd`` (position
targets by name) under the hand's command policy (:mod:`avo_core.robots.command_policy`, the
CAN driver's: any subset of joints, targets beyond the limits or further than
``hardware.command.max_step`` from the measured position clipped and logged, malformed commands
refused with a logged reason and the last valid target held; the sim's PD has no velocity
feed-forward, so a command's velocities are checked and not used) and serves ``/sim/reset``
(avo_msgs/srv/ResetSim). Sim time keeps running across resets. ``/sim/fault``
(avo_msgs/srv/InjectFault) silences one stream (``mocap``, ``joint_states``, ``clock``, or
``all``) for a span of sim time while the physics goes on: the faults of a lab's graph (a mocap
drop-out, a stalled driver, a stopped clock), injected mid-task.

The physics runs on its own thread at ``sim.node.real_time_factor`` x real time (0: as fast
as it goes); callbacks run on the executor and share the world under a lock.

Run: ``python -m sim_bridge.node --params FILE``.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Sequence
from typing import Any

import numpy as np
from avo_msgs.srv import InjectFault, ResetSim
from geometry_msgs.msg import TransformStamped
from rclpy.context import Context
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState

from avo_core.robots.command_policy import CommandPolicy, CommandResult
from avo_core.robots.names import JOINT_NAMES
from avo_rclpy import GraphNode, exit_process, qos, run_node, to_time
from sim_bridge.env import InfeasibleStartError, ScrewdriverEnv
from sim_bridge.sensors import RateSampler, ViconEmulator, interpolate

# The streams /sim/fault can silence.
FAULT_STREAMS = ("mocap", "joint_states", "clock")


class SimBridgeNode(GraphNode):
    """``SimBridgeNode(cfg)``: resets the world with ``sim.node.seed`` and starts the physics."""

    def __init__(self, cfg: dict[str, Any], context: Context | None = None, start: bool = True) -> None:
        super().__init__("sim_bridge", context=context)
        node_cfg = cfg["sim"]["node"]
        ros = cfg["ros"]
        self.cfg = cfg
        self.rtf = float(node_cfg["real_time_factor"])
        if self.rtf < 0:
            raise ValueError(
                f"sim.node.real_time_factor must be >= 0 (0 = as fast as possible), got {self.rtf}"
            )
        self.max_lag = float(node_cfg["max_lag"])
        self.env = ScrewdriverEnv(cfg)
        self.env.reset(seed=int(node_cfg["seed"]))
        self._lock = threading.Lock()
        self.steps = 0
        self.rejected = 0
        self.last_rejection = ""
        self._js = RateSampler(float(node_cfg["joint_states_rate"]), what="sim.node.joint_states_rate")
        self._clock = RateSampler(float(node_cfg["clock_rate"]), what="sim.node.clock_rate")
        v = node_cfg["vicon"]
        self.vicon = ViconEmulator(
            float(v["rate"]),
            float(v["position_noise"]),
            float(v["rotation_noise"]),
            float(v["latency"]),
            float(v["dropout"]),
            seed=int(node_cfg["seed"]),
            dropout_mode=str(v["dropout_mode"]),
        )
        self._parent, self._child = str(v["parent_frame"]), str(v["child_frame"])
        self._pivot = np.asarray(cfg["scene"]["screwdriver"]["pivot_pos"], dtype=float)
        self.command_policy = CommandPolicy.from_config(cfg)
        topics, depths = ros["topics"], ros["qos"]
        self.js_pub = self.create_publisher(
            JointState, topics["joint_states"], qos(depths["sensor_depth"], False)
        )
        self.mocap_pub = self.create_publisher(
            TransformStamped, topics["mocap"], qos(depths["sensor_depth"], False)
        )
        self.clock_pub = self.create_publisher(Clock, topics["clock"], qos(1, True))
        self.create_subscription(
            JointState, topics["joint_cmd"], self._on_cmd, qos(depths["command_depth"], True)
        )
        self.create_service(ResetSim, str(node_cfg["reset_service"]), self._on_reset)
        self.max_fault = float(node_cfg["max_fault_s"])
        self.silent_until = dict.fromkeys(FAULT_STREAMS, -1.0)  # stream -> sim time it resumes
        self.create_service(InjectFault, str(node_cfg["fault_service"]), self._on_fault)
        self._prev = self._sample()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, name="sim_bridge_physics", daemon=True)
        if start:
            self._thread.start()
        self.get_logger().info(
            f"up: seed {node_cfg['seed']}, real-time factor {self.rtf:g}, joint_states "
            f"{node_cfg['joint_states_rate']:g} Hz, vicon {v['rate']:g} Hz on {topics['mocap']}, "
            f"/clock {node_cfg['clock_rate']:g} Hz"
        )

    # ----------------------------------------------------------------------- physics
    @property
    def sim_time(self) -> float:
        """Seconds of simulated time since the node started (continues across resets)."""
        return self.steps * self.env.dt

    def _sample(self) -> tuple[float, np.ndarray, np.ndarray, np.ndarray]:
        q, qd = self.env.joint_state()
        return self.sim_time, q, qd, self.env.tau

    def step_once(self) -> None:
        """One physics step and the publications that fall due in it (holds the lock)."""
        with self._lock:
            self.env.advance(1)
            self.steps += 1
            now = self._sample()
            t = now[0]
            quiet = {k for k, until in self.silent_until.items() if t < until}
            for ts in self._js.due(t):
                if "joint_states" not in quiet:
                    self._publish_joints(ts, now)
            if self.vicon.sampler.next_time <= t + 1e-9:  # a frame is due: read the true pose
                self.vicon.capture(t, self._pivot, self.env.object_quat())
            for frame in self.vicon.ready(t):
                if "mocap" not in quiet:
                    self._publish_mocap(frame.stamp, frame.position, frame.quat)
            self._prev = now
        if self._clock.due(t) and "clock" not in quiet:
            self.clock_pub.publish(Clock(clock=to_time(t)))

    def _loop(self) -> None:
        wall0, sim0 = time.monotonic(), self.sim_time
        while not self._stop.is_set():
            try:
                self.step_once()
            except Exception as exc:  # the context went down under us, or pybullet failed
                if not self._stop.is_set():
                    self.get_logger().error(f"physics loop stopped: {exc}")
                return
            if self.rtf > 0:
                ahead = wall0 + (self.sim_time - sim0) / self.rtf - time.monotonic()
                if ahead > 0:
                    self._stop.wait(ahead)
                elif ahead < -self.max_lag:
                    wall0, sim0 = time.monotonic(), self.sim_time

    # -------------------------------------------------------------------- publishing
    def _publish_joints(self, ts: float, now: tuple[float, np.ndarray, np.ndarray, np.ndarray]) -> None:
        t0, q0, qd0, tau0 = self._prev
        t1, q1, qd1, tau1 = now
        msg = JointState()
        msg.header.stamp = to_time(ts)
        msg.name = list(JOINT_NAMES)
        msg.position = interpolate(t0, q0, t1, q1, ts).tolist()
        msg.velocity = interpolate(t0, qd0, t1, qd1, ts).tolist()
        msg.effort = tau1.tolist()
        self.js_pub.publish(msg)

    def _publish_mocap(self, stamp: float, pos: np.ndarray, quat: np.ndarray) -> None:
        msg = TransformStamped()
        msg.header.stamp = to_time(stamp)
        msg.header.frame_id = self._parent
        msg.child_frame_id = self._child
        msg.transform.translation.x, msg.transform.translation.y, msg.transform.translation.z = (
            float(x) for x in pos
        )
        r = msg.transform.rotation
        r.x, r.y, r.z, r.w = (float(x) for x in quat)
        self.mocap_pub.publish(msg)

    # --------------------------------------------------------------------- callbacks
    def _on_cmd(self, msg: JointState) -> None:
        self.command(msg.name, msg.position, msg.velocity, msg.effort)

    def command(
        self,
        names: Sequence[str],
        positions: Sequence[float],
        velocities: Sequence[float] = (),
        efforts: Sequence[float] = (),
    ) -> CommandResult:
        """Set position targets of the named joints, as the CAN driver's ``command`` does."""
        with self._lock:
            q, _ = self.env.joint_state()
            res = self.command_policy.check(
                names, positions, velocities, efforts, q, self.env.lower, self.env.upper
            )
            if res.accepted:
                target = self.env.q_target.copy()
                target[res.index] = res.position
                self.env.set_target(target)
            else:
                self.rejected += 1
                self.last_rejection = res.message
        if not res.accepted:
            self.get_logger().warning(f"{res.message}; holding the last valid target")
        elif res.clipped:
            self.get_logger().warning(res.message)
        return res

    def _on_reset(self, request: ResetSim.Request, response: ResetSim.Response) -> ResetSim.Response:
        with self._lock:
            try:
                obs = self.env.reset(seed=int(request.seed))
            except (InfeasibleStartError, ValueError) as exc:
                response.success = False
                response.message = str(exc)
                self.get_logger().warning(f"reset refused: {exc}")
                return response
            self._prev = self._sample()
        response.success = True
        response.message = f"reset with seed {request.seed} ({self.env.reset_attempts} attempt(s))"
        response.joint_positions = obs.q.tolist()
        response.object_euler = obs.object_euler.tolist()
        return response

    def _on_fault(self, request: InjectFault.Request, response: InjectFault.Response) -> InjectFault.Response:
        fault, duration = str(request.fault), float(request.duration_s)
        streams = FAULT_STREAMS if fault == "all" else (fault,)
        response.success = False
        if fault != "all" and fault not in FAULT_STREAMS:
            response.message = f"unknown fault '{fault}'; use one of {', '.join((*FAULT_STREAMS, 'all'))}"
        elif not 0 < duration <= self.max_fault:
            response.message = (
                f"fault duration {duration} s is outside (0, {self.max_fault:g}] s (sim.node.max_fault_s)"
            )
        else:
            with self._lock:
                t = self.sim_time
                for k in streams:
                    self.silent_until[k] = t + duration
            response.success = True
            response.message = f"{fault} silent for {duration:g} s of sim time, from {t:.3f} s"
        if response.success:
            self.get_logger().warning(f"fault injected: {response.message}")
        else:
            self.get_logger().warning(f"fault refused: {response.message}")
        return response

    def destroy_node(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=2.0)
        self.env.close()
        super().destroy_node()


def main(argv: Sequence[str] | None = None) -> int:
    # poll: this node has no ROS timers (the physics thread publishes), so a blocking spin()
    # would never see a signal.
    return run_node(
        lambda cfg, args, ctx: SimBridgeNode(cfg, context=ctx),
        argv,
        "sim_bridge.node",
        startup_errors=(ValueError, OSError, InfeasibleStartError),
        poll=True,
    )


if __name__ == "__main__":
    exit_process(main())
