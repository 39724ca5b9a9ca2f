"""``avo view``: the running graph in 3D for Foxglove, live over a websocket and into an MCAP file.

Subscribes beside a launched graph (sim or hardware) to what its nodes publish and turns it into
Foxglove's well-known messages with the foxglove-sdk: one SDK context feeds its websocket server
(``ws://HOST:PORT``, ``ros.view``) and, with ``--mcap FILE``, its MCAP writer, so the live view
and the file carry the same channels:

==========================  ========================  ================================================
channel                     schema                    from
==========================  ========================  ================================================
``/avo/scene/tf``           foxglove.FrameTransforms  /avo/state: world -> palm_link -> every link at
                                                      the measured joints; world -> screwdriver
``/avo/scene/hand``         foxglove.SceneUpdate      the URDF's visual shapes, one entity per link in
                                                      its own frame (frame locked)
``/avo/scene/screwdriver``  foxglove.SceneUpdate      the object model's part cylinders, frame
                                                      ``screwdriver``
``/avo/scene/plan``         foxglove.SceneUpdate      /avo/plan: the best plan's fingertip paths, every
                                                      particle's, the planned contact forces as arrows
                                                      (at the planned tips), the planned cap path
``/avo/scene/contact``      foxglove.SceneUpdate      /avo/contact_mode and /avo/events: a marker on
                                                      each planned fingertip (in contact / regrasping),
                                                      a caption with the sub-task, step and last event
``/avo/scene/state``        JSON                      the joints and object angles drawn, validity
``/avo/scene/contact_mode`` JSON                      /avo/contact_mode's fields
``/avo/scene/events``       foxglove.Log              /avo/events, one line each
==========================  ========================  ================================================

Every timestamp is the wall-clock time the view received the input (the graph's stamps are sim
time in the sim), so transforms and entities of one update line up in playback. The geometry is
:mod:`avo_core.scene` (the shipped URDF, the planner's FK and object model); nothing here knows
the robot.
"""

from __future__ import annotations

import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TextIO

import numpy as np

from avo_core.robots.allegro import FINGERS, JOINT_NAMES, PLANNED_FINGERS
from avo_core.scene import (
    RGBA,
    SCREWDRIVER_FRAME,
    WORLD_FRAME,
    HandScene,
    ScrewdriverScene,
    Shape,
    matrix_to_quat,
    quat_from_x_to,
    rgba,
)
from avo_ros.tools import Interrupted, ToolError, UsageError, tool

CHANNELS = {
    "tf": "/avo/scene/tf",
    "hand": "/avo/scene/hand",
    "screwdriver": "/avo/scene/screwdriver",
    "plan": "/avo/scene/plan",
    "contact": "/avo/scene/contact",
    "state": "/avo/scene/state",
    "contact_mode": "/avo/scene/contact_mode",
    "events": "/avo/scene/events",
}

# What each input topic (a ros.topics key) gives the scene, for the "waiting for" line.
INPUTS = {
    "state": ("avo_msgs/msg/TaskState", "the hand's joints and the screwdriver's pose"),
    "plan": ("avo_msgs/msg/Plan", "the plan's fingertip paths, particles and contact forces"),
    "contact_mode": ("avo_msgs/msg/ContactMode", "the contact mode"),
    "events": ("avo_msgs/msg/TaskEvent", "the task events"),
}

EVENT_NAMES = ("STARTED", "SUBTASK_SWITCHED", "STEP_DONE", "DROPPED", "FINISHED", "ABORTED", "HAND")


@dataclass(frozen=True)
class ViewSettings:
    host: str
    port: int
    rate_hz: float
    force_scale: float
    path_width: float
    particle_width: float
    arrow_shaft: float
    arrow_head: float
    contact_marker_scale: float
    caption_height: float
    colors: dict[str, RGBA]
    topics: dict[str, str]

    @classmethod
    def from_config(
        cls, cfg: dict[str, Any], host: str | None = None, port: int | None = None
    ) -> ViewSettings:
        v = cfg["ros"]["view"]
        port = int(v["port"] if port is None else port)
        if not 0 <= port <= 65535:
            raise UsageError(f"--port {port}: a TCP port is 0..65535 (0 picks a free one)")
        rate = float(v["rate_hz"])
        if not rate > 0:
            raise ValueError(f"ros.view.rate_hz must be > 0, got {rate}")
        keys = (
            "force_scale_m_per_n",
            "path_width_m",
            "particle_width_m",
            "arrow_shaft_diameter_m",
            "arrow_head_diameter_m",
            "contact_marker_scale",
            "caption_height_m",
        )
        for key in keys:
            if not float(v[key]) > 0:
                raise ValueError(f"ros.view.{key} must be > 0, got {v[key]}")
        return cls(
            host=str(v["host"] if host is None else host),
            port=port,
            rate_hz=rate,
            force_scale=float(v["force_scale_m_per_n"]),
            path_width=float(v["path_width_m"]),
            particle_width=float(v["particle_width_m"]),
            arrow_shaft=float(v["arrow_shaft_diameter_m"]),
            arrow_head=float(v["arrow_head_diameter_m"]),
            contact_marker_scale=float(v["contact_marker_scale"]),
            caption_height=float(v["caption_height_m"]),
            colors={k: rgba(c, f"ros.view.colors.{k}") for k, c in v["colors"].items()},
            topics={k: str(cfg["ros"]["topics"][k]) for k in INPUTS},
        )


def _stamp(ns: int) -> Any:
    from foxglove.messages import Timestamp

    return Timestamp(ns // 1_000_000_000, ns % 1_000_000_000)


def _pose(t: np.ndarray) -> Any:
    from foxglove.messages import Pose, Quaternion, Vector3

    x, y, z, w = matrix_to_quat(t[:3, :3])
    p = t[:3, 3]
    return Pose(
        position=Vector3(x=float(p[0]), y=float(p[1]), z=float(p[2])),
        orientation=Quaternion(x=float(x), y=float(y), z=float(z), w=float(w)),
    )


def _color(c: RGBA) -> Any:
    from foxglove.messages import Color

    return Color(r=c[0], g=c[1], b=c[2], a=c[3])


def _primitives(shapes: tuple[Shape, ...]) -> dict[str, list[Any]]:
    from foxglove.messages import CubePrimitive, CylinderPrimitive, SpherePrimitive, Vector3

    kinds = {"box": ("cubes", CubePrimitive), "sphere": ("spheres", SpherePrimitive)}
    out: dict[str, list[Any]] = {"cubes": [], "spheres": [], "cylinders": []}
    for s in shapes:
        size = Vector3(x=float(s.size[0]), y=float(s.size[1]), z=float(s.size[2]))
        if s.kind == "cylinder":
            out["cylinders"].append(
                CylinderPrimitive(
                    pose=_pose(s.pose), size=size, bottom_scale=1.0, top_scale=1.0, color=_color(s.rgba)
                )
            )
        else:
            field, cls = kinds[s.kind]
            out[field].append(cls(pose=_pose(s.pose), size=size, color=_color(s.rgba)))
    return out


def _points(xyz: np.ndarray) -> list[Any]:
    from foxglove.messages import Point3

    return [Point3(x=float(p[0]), y=float(p[1]), z=float(p[2])) for p in xyz]


def _plan_arrays(plan: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Best joints (T, 16), object angles (T, 3), forces (T, F, 3) and particles' joints (N, T, 16)."""
    q = np.array([list(p.positions) for p in plan.joints.points], dtype=float).reshape(-1, len(JOINT_NAMES))
    t = q.shape[0]
    euler = np.asarray(plan.object_euler, dtype=float).reshape(t, 3) if t else np.zeros((0, 3))
    forces = np.asarray(plan.contact_forces, dtype=float)
    forces = forces.reshape(t, -1, 3) if t and forces.size else np.zeros((t, 0, 3))
    particles = np.asarray(getattr(plan, "particle_joints", ()), dtype=float)
    if t and particles.size:
        particles = particles.reshape(-1, t, len(JOINT_NAMES))
    else:
        particles = np.zeros((0, t, len(JOINT_NAMES)))
    return q, euler, forces, particles


class SceneWriter:
    """Turns the graph's messages into the scene channels of one foxglove-sdk context."""

    def __init__(self, cfg: dict[str, Any], settings: ViewSettings, context: Any) -> None:
        import foxglove
        from foxglove.channels import FrameTransformsChannel, LogChannel, SceneUpdateChannel

        self.s = settings
        self.hand = HandScene(cfg)
        self.screwdriver = ScrewdriverScene(
            cfg,
            {k[len("screwdriver_") :]: c for k, c in settings.colors.items() if k.startswith("screwdriver_")},
        )
        self.fingers: list[str] = []  # the contact mode's fingers (the plan's force order)
        self.mode: Any = None
        self.last_event = ""
        self.tf = FrameTransformsChannel(CHANNELS["tf"], context=context)
        self.hand_ch = SceneUpdateChannel(CHANNELS["hand"], context=context)
        self.sd_ch = SceneUpdateChannel(CHANNELS["screwdriver"], context=context)
        self.plan_ch = SceneUpdateChannel(CHANNELS["plan"], context=context)
        self.contact_ch = SceneUpdateChannel(CHANNELS["contact"], context=context)
        self.events_ch = LogChannel(CHANNELS["events"], context=context)
        self.state_ch = foxglove.Channel(
            CHANNELS["state"],
            schema={
                "type": "object",
                "properties": {
                    "joint_names": {"type": "array", "items": {"type": "string"}},
                    "position": {"type": "array", "items": {"type": "number"}},
                    "object_orientation": {"type": "array", "items": {"type": "number"}},
                    "object_euler": {"type": "array", "items": {"type": "number"}},
                    "valid": {"type": "boolean"},
                    "invalid_reason": {"type": "string"},
                },
            },
            context=context,
        )
        self.mode_ch = foxglove.Channel(
            CHANNELS["contact_mode"],
            schema={
                "type": "object",
                "properties": {
                    "subtask": {"type": "string"},
                    "subtask_index": {"type": "integer"},
                    "finger_names": {"type": "array", "items": {"type": "string"}},
                    "in_contact": {"type": "array", "items": {"type": "boolean"}},
                    "step": {"type": "integer"},
                    "horizon": {"type": "integer"},
                },
            },
            context=context,
        )
        self._hand_prims = {link: _primitives(self.hand.shapes.get(link, ())) for link in self.hand.links}
        self._sd_prims = _primitives(self.screwdriver.shapes)

    # ------------------------------------------------------------------ inputs
    def state(self, msg: Any, ns: int) -> None:
        """/avo/state: the hand at its measured joints and the screwdriver at its measured pose."""
        from foxglove.messages import (
            FrameTransform,
            FrameTransforms,
            Quaternion,
            SceneEntity,
            SceneUpdate,
            Vector3,
        )

        q = np.asarray(msg.position, dtype=float)
        o = msg.object_orientation
        quat = [float(o.x), float(o.y), float(o.z), float(o.w)]
        if q.shape != (len(JOINT_NAMES),) or not np.all(np.isfinite(q)) or not np.all(np.isfinite(quat)):
            return  # an invalid state's numbers may be unset; the JSON below still says why
        stamp = _stamp(ns)
        pairs = [
            *self.hand.joint_transforms(q),
            (WORLD_FRAME, SCREWDRIVER_FRAME, self.screwdriver.pose_from_quat(quat)),
        ]
        transforms = []
        for parent, child, t in pairs:
            x, y, z, w = matrix_to_quat(t[:3, :3])
            transforms.append(
                FrameTransform(
                    timestamp=stamp,
                    parent_frame_id=parent,
                    child_frame_id=child,
                    translation=Vector3(x=float(t[0, 3]), y=float(t[1, 3]), z=float(t[2, 3])),
                    rotation=Quaternion(x=float(x), y=float(y), z=float(z), w=float(w)),
                )
            )
        self.tf.log(FrameTransforms(transforms=transforms), log_time=ns)
        self.hand_ch.log(
            SceneUpdate(
                entities=[
                    SceneEntity(timestamp=stamp, frame_id=link, id=f"hand/{link}", frame_locked=True, **prims)
                    for link, prims in self._hand_prims.items()
                ]
            ),
            log_time=ns,
        )
        self.sd_ch.log(
            SceneUpdate(
                entities=[
                    SceneEntity(
                        timestamp=stamp,
                        frame_id=SCREWDRIVER_FRAME,
                        id="screwdriver",
                        frame_locked=True,
                        **self._sd_prims,
                    )
                ]
            ),
            log_time=ns,
        )
        self.state_ch.log(
            {
                "joint_names": list(msg.joint_names) or list(JOINT_NAMES),
                "position": [float(v) for v in q],
                "object_orientation": quat,
                "object_euler": [float(v) for v in msg.object_euler],
                "valid": bool(msg.valid),
                "invalid_reason": str(msg.invalid_reason),
            },
            log_time=ns,
        )

    def plan(self, msg: Any, ns: int) -> None:
        """/avo/plan: fingertip paths of the best plan and of every particle, force arrows, cap path."""
        from foxglove.messages import (
            ArrowPrimitive,
            LinePrimitive,
            LinePrimitiveLineType,
            SceneEntity,
            SceneUpdate,
        )

        q, euler, forces, particles = _plan_arrays(msg)
        if q.shape[0] == 0:
            return
        stamp, c = _stamp(ns), self.s.colors
        best_tips = self.hand.fingertip_paths(q)  # (T, 4, 3)
        best = [
            LinePrimitive(
                type=LinePrimitiveLineType.LineStrip,
                thickness=self.s.path_width,
                points=_points(best_tips[:, f]),
                color=_color(c["best_path"]),
            )
            for f in range(len(FINGERS))
        ]
        lines = []
        if particles.shape[0]:
            tips = self.hand.fingertip_paths(particles)  # (N, T, 4, 3)
            for n in range(tips.shape[0]):
                for f in range(len(FINGERS)):
                    lines.append(
                        LinePrimitive(
                            type=LinePrimitiveLineType.LineStrip,
                            thickness=self.s.particle_width,
                            points=_points(tips[n, :, f]),
                            color=_color(c["particle_path"]),
                        )
                    )
        arrows = []
        fingers = self.fingers or list(PLANNED_FINGERS)  # before any contact mode: the task's default
        for j, name in enumerate(fingers[: forces.shape[1]]):
            if name not in FINGERS:
                continue
            f_idx = FINGERS.index(name)
            for t in range(q.shape[0]):
                force = forces[t, j]
                mag = float(np.linalg.norm(force))
                if mag == 0.0 or not math.isfinite(mag):
                    continue
                length = mag * self.s.force_scale
                arrows.append(
                    ArrowPrimitive(
                        pose=_arrow_pose(best_tips[t, f_idx], force),
                        shaft_length=0.75 * length,
                        shaft_diameter=self.s.arrow_shaft,
                        head_length=0.25 * length,
                        head_diameter=self.s.arrow_head,
                        color=_color(c["force"]),
                    )
                )
        cap = self.screwdriver.cap_path(euler)
        cap_line = LinePrimitive(
            type=LinePrimitiveLineType.LineStrip,
            thickness=self.s.path_width,
            points=_points(cap),
            color=_color(c["cap_path"]),
        )
        ents = [
            SceneEntity(timestamp=stamp, frame_id=WORLD_FRAME, id="plan/best", lines=best),
            SceneEntity(timestamp=stamp, frame_id=WORLD_FRAME, id="plan/particles", lines=lines),
            SceneEntity(timestamp=stamp, frame_id=WORLD_FRAME, id="plan/forces", arrows=arrows),
            SceneEntity(timestamp=stamp, frame_id=WORLD_FRAME, id="plan/cap", lines=[cap_line]),
        ]
        self.plan_ch.log(SceneUpdate(entities=ents), log_time=ns)

    def contact_mode(self, msg: Any, ns: int) -> None:
        """/avo/contact_mode: JSON, and a marker on each planned fingertip."""
        self.mode = msg
        self.fingers = [str(f) for f in msg.finger_names]
        self.mode_ch.log(
            {
                "subtask": str(msg.subtask),
                "subtask_index": int(msg.subtask_index),
                "finger_names": self.fingers,
                "in_contact": [bool(b) for b in msg.in_contact],
                "step": int(msg.step),
                "horizon": int(msg.horizon),
            },
            log_time=ns,
        )
        self._contact(ns)

    def event(self, msg: Any, ns: int) -> None:
        """/avo/events: a Log line, and the caption's last event."""
        from foxglove.messages import Log, LogLevel

        kind = int(msg.event)
        name = EVENT_NAMES[kind] if 0 <= kind < len(EVENT_NAMES) else f"event {kind}"
        text = f"{name} {msg.subtask} (sub-task {msg.subtask_index}) step {msg.step}"
        if msg.detail:
            text += f": {msg.detail}"
        level = LogLevel.Warning if name in ("DROPPED", "ABORTED") else LogLevel.Info
        self.events_ch.log(
            Log(timestamp=_stamp(ns), level=level, message=text, name="avo/events"), log_time=ns
        )
        self.last_event = text
        self._contact(ns)

    def _contact(self, ns: int) -> None:
        from foxglove.messages import SceneEntity, SceneUpdate, SpherePrimitive, TextPrimitive, Vector3

        stamp, c = _stamp(ns), self.s.colors
        ents = []
        lines = []
        if self.mode is not None:
            d = 2.0 * float(self.hand.model.tip_radius) * self.s.contact_marker_scale
            for name, bit in zip(self.fingers, self.mode.in_contact, strict=False):
                if name not in FINGERS:
                    continue
                ents.append(
                    SceneEntity(
                        timestamp=stamp,
                        frame_id=f"{name}_tip",
                        id=f"contact/{name}",
                        frame_locked=True,
                        spheres=[
                            SpherePrimitive(
                                size=Vector3(x=d, y=d, z=d),
                                color=_color(c["in_contact" if bit else "regrasp"]),
                            )
                        ],
                    )
                )
            contact = [f for f, b in zip(self.fingers, self.mode.in_contact, strict=False) if b]
            lines.append(
                f"{self.mode.subtask} step {self.mode.step}/{int(self.mode.step) + int(self.mode.horizon)}: "
                f"in contact {', '.join(contact) or 'none'}"
            )
        if self.last_event:
            lines.append(self.last_event)
        top = np.eye(4)
        top[:3, 3] = self.screwdriver.pivot + np.array([0.0, 0.0, self.screwdriver.model.length + 0.05])
        ents.append(
            SceneEntity(
                timestamp=stamp,
                frame_id=WORLD_FRAME,
                id="contact/caption",
                texts=[
                    TextPrimitive(
                        pose=_pose(top),
                        billboard=True,
                        font_size=self.s.caption_height,
                        color=_color(c["caption"]),
                        text="\n".join(lines),
                    )
                ],
            )
        )
        self.contact_ch.log(SceneUpdate(entities=ents), log_time=ns)


def _arrow_pose(at: np.ndarray, direction: np.ndarray) -> Any:
    """An arrow's pose: its +x along ``direction`` (3,), its tail at ``at`` (3,)."""
    from foxglove.messages import Pose, Quaternion, Vector3

    x, y, z, w = quat_from_x_to(direction)
    return Pose(
        position=Vector3(x=float(at[0]), y=float(at[1]), z=float(at[2])),
        orientation=Quaternion(x=float(x), y=float(y), z=float(z), w=float(w)),
    )


def _check_mcap(path: str) -> Path:
    p = Path(path)
    if p.exists():
        raise UsageError(f"--mcap {p} exists; choose a new file (the view never overwrites one)")
    if not p.parent.is_dir():
        raise UsageError(f"--mcap {p}: its folder {p.parent} does not exist (or is a file); make it first")
    return p


def _start_server(settings: ViewSettings, context: Any) -> Any:
    import foxglove

    try:
        return foxglove.start_server(name="avo view", host=settings.host, port=settings.port, context=context)
    except Exception as exc:  # the SDK raises RuntimeError with the OS's reason
        text = str(exc)
        where = f"{settings.host}:{settings.port}"
        if "in use" in text.lower() or "98" in text:
            raise ToolError(
                f"port {settings.port} on {settings.host} is in use (another avo view or Foxglove bridge?): "
                "stop that process, or pass --port N (--port 0 picks a free one)"
            ) from None
        raise ToolError(f"cannot serve the websocket on {where}: {text}; pass --host/--port") from None


def view(
    cfg: dict[str, Any],
    host: str | None,
    port: int | None,
    mcap: str | None,
    serve: bool,
    duration: float | None,
    timeout: float,
    out: TextIO | None = None,
) -> int:
    """Serve (and with ``mcap`` record) the scene until Ctrl-C / SIGTERM or ``duration`` s.

    Exit 0; 1 when ``duration`` ran out with no /avo/state received (no graph running)."""
    from avo_msgs.msg import ContactMode, Plan, TaskEvent, TaskState

    from avo_rclpy import latched_qos, reliable_qos

    out = out or sys.stdout
    settings = ViewSettings.from_config(cfg, host, port)
    if not serve and mcap is None:
        raise UsageError(
            "--no-server without --mcap FILE would show nothing: give --mcap, or drop --no-server"
        )
    mcap_path = _check_mcap(mcap) if mcap is not None else None
    import foxglove

    context = foxglove.Context()
    writer = SceneWriter(cfg, settings, context)
    server = _start_server(settings, context) if serve else None
    recorder = foxglove.open_mcap(mcap_path, context=context) if mcap_path is not None else None
    if server is not None:
        out.write(
            f"serving the scene on ws://{settings.host}:{server.port}: in Foxglove, Open connection -> "
            "Foxglove WebSocket, that URL\n"
        )
    if mcap_path is not None:
        out.write(f"writing the scene channels to {mcap_path}\n")
    out.flush()
    qos = cfg["ros"]["qos"]
    topics = settings.topics
    latest: dict[str, Any] = {}
    counts = {k: 0 for k in INPUTS}

    def keep(key: str) -> Any:
        def on(msg: Any) -> None:
            counts[key] += 1
            ns = time.time_ns()
            try:
                if key == "state":
                    latest["state"] = msg
                elif key == "plan":
                    writer.plan(msg, ns)
                elif key == "contact_mode":
                    writer.contact_mode(msg, ns)
                else:
                    writer.event(msg, ns)
            except ValueError as exc:  # a malformed message (array sizes that do not fit): skip it
                out.write(f"skipping a {topics[key]} message: {exc}\n")
                out.flush()

        return on

    stopped = ""
    try:
        with tool("avo_view") as t:
            node = t.node
            node.create_subscription(
                TaskState, topics["state"], keep("state"), reliable_qos(qos["state_depth"])
            )
            node.create_subscription(Plan, topics["plan"], keep("plan"), latched_qos(qos["plan_depth"]))
            node.create_subscription(
                ContactMode,
                topics["contact_mode"],
                keep("contact_mode"),
                latched_qos(qos["contact_mode_depth"]),
            )
            node.create_subscription(
                TaskEvent, topics["events"], keep("events"), latched_qos(qos["events_depth"])
            )
            start = time.monotonic()
            end = start + duration if duration is not None else math.inf
            period = 1.0 / settings.rate_hz
            next_draw = start
            told_waiting = False
            told_receiving = False
            while time.monotonic() < end:
                t.spin_once(min(0.02, period))
                now = time.monotonic()
                if "state" in latest and now >= next_draw:  # the newest state, rate_hz at most
                    try:
                        writer.state(latest.pop("state"), time.time_ns())
                    except ValueError as exc:
                        out.write(f"skipping a {topics['state']} message: {exc}\n")
                    next_draw = now + period
                if not told_receiving and counts["state"]:
                    out.write(f"receiving {topics['state']}: the hand and the screwdriver are drawn\n")
                    out.flush()
                    told_receiving = True
                if not told_waiting and now - start >= timeout:
                    missing = [k for k in INPUTS if not counts[k] and node.count_publishers(topics[k]) == 0]
                    if missing:
                        out.write(
                            "waiting for topics with no publisher yet (is a graph running, `avo launch sim` "
                            "or `avo launch hardware`, with this ROS_DOMAIN_ID?):\n"
                        )
                        for k in missing:
                            typ, what = INPUTS[k]
                            out.write(f"  {topics[k]} [{typ}]: {what}\n")
                        out.flush()
                    told_waiting = True
            stopped = "--duration reached"
    except Interrupted:
        stopped = "stopped by a signal"
    finally:
        if recorder is not None:
            recorder.close()
        if server is not None:
            server.stop()
    received = ", ".join(f"{topics[k]}: {n}" for k, n in counts.items())
    out.write(f"avo view: {stopped}; received {received}\n")
    out.flush()
    if duration is not None and not counts["state"]:
        raise ToolError(
            f"no message on {topics['state']} in {duration:g} s: no graph is running in this ROS domain; "
            "start one (`avo launch sim`) with the same ROS_DOMAIN_ID"
        )
    return 0
