"""``avo view``: the scene channels over the foxglove-sdk websocket and in MCAP, read back by
independent clients (the ``websockets`` package speaking Foxglove's ws protocol, the ``mcap``
package, ``protobuf`` decoding with the schemas the channels carry).

- beside the launched sim graph: a websocket client receives the hand's 21 links (the palm and
  the 20 below it) in their own frames, the transforms of the measured joints (the tips checked
  against the planner's FK at the joints the view drew) and the screwdriver at the object model's
  pivot; after a task starts, the plan's fingertip paths; the MCAP file written at the same time
  holds the same channels;
- the plan's drawing (every particle's paths, force arrows at the planned tips) from a Plan
  message written in-process;
- bad input: no graph (the topics it waits for are named), a port in use (named, with what to do).
"""

from __future__ import annotations

import base64
import json
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from avo_msgs.msg import ContactMode, Plan, TaskEvent
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from mcap.reader import make_reader
from std_srvs.srv import Trigger
from trajectory_msgs.msg import JointTrajectoryPoint

from avo_core.cli import main as avo
from avo_core.config import load_config
from avo_core.robots.allegro import JOINT_NAMES, HandModel
from avo_core.scene import HandScene
from avo_ros.view import CHANNELS, SceneWriter, ViewSettings
from tests.params import tiny_graph
from tests.ros.conftest import launched_sim

pytestmark = pytest.mark.ros

CFG = load_config()
HAND = HandScene(CFG)
FK = HandModel(CFG, dtype=torch.float64)

SMALL = tiny_graph(particles=3, first=2, extra={"ros": {"planner": {"budget": "low"}}})


# ----------------------------------------------------------------------------- decoding helpers
def protobuf_decoder(schema_name: str, descriptor_set: bytes) -> Any:
    """``bytes -> message`` for a protobuf schema carried as a FileDescriptorSet (Foxglove's way)."""
    fds = descriptor_pb2.FileDescriptorSet.FromString(descriptor_set)
    pool = descriptor_pool.DescriptorPool()
    pending = list(fds.file)
    while pending:  # add each file once its dependencies are in
        added = [f for f in pending if all(_known(pool, d) for d in f.dependency)]
        assert added, f"unresolvable imports in {[f.name for f in pending]}"
        for f in added:
            pool.Add(f)
            pending.remove(f)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(schema_name)).FromString


def _known(pool: Any, name: str) -> bool:
    try:
        pool.FindFileByName(name)
    except KeyError:
        return False
    return True


def decoder(encoding: str, schema_name: str, schema: bytes) -> Any:
    if encoding == "json":
        return lambda data: json.loads(bytes(data))
    assert encoding == "protobuf", encoding
    return protobuf_decoder(schema_name, schema)


class FoxgloveWsClient:
    """A Foxglove ws-protocol client (subprotocol foxglove.sdk.v1, the SDK server's): subscribes to every
    advertised channel, decodes what arrives."""

    def __init__(self, url: str) -> None:
        from websockets.sync.client import connect

        self.ws = connect(url, subprotocols=["foxglove.sdk.v1"], open_timeout=20, max_size=None)
        self.channels: dict[int, dict[str, Any]] = {}
        self.subs: dict[int, tuple[str, Any]] = {}
        self.messages: list[tuple[str, int, Any]] = []  # (topic, log time ns, decoded)
        self.server_info: dict[str, Any] = {}

    def pump(self, done: Any, timeout: float) -> bool:
        end = time.monotonic() + timeout
        while not done() and time.monotonic() < end:
            try:
                frame = self.ws.recv(timeout=0.2)
            except TimeoutError:
                continue
            if isinstance(frame, str):
                self._control(json.loads(frame))
            elif frame[0] == 1:  # MESSAGE_DATA: opcode, subscription id, log time, payload
                sub, ns = struct.unpack_from("<IQ", frame, 1)
                topic, decode = self.subs[sub]
                self.messages.append((topic, ns, decode(frame[13:])))
        return bool(done())

    def _control(self, msg: dict[str, Any]) -> None:
        if msg["op"] == "serverInfo":
            self.server_info = msg
        elif msg["op"] == "advertise":
            subscriptions = []
            for ch in msg["channels"]:
                schema = ch["schema"]
                raw = base64.b64decode(schema) if ch["encoding"] == "protobuf" else schema.encode()
                sub = len(self.subs) + 1
                self.subs[sub] = (ch["topic"], decoder(ch["encoding"], ch["schemaName"], raw))
                self.channels[ch["id"]] = ch
                subscriptions.append({"id": sub, "channelId": ch["id"]})
            self.ws.send(json.dumps({"op": "subscribe", "subscriptions": subscriptions}))

    def of(self, topic: str) -> list[tuple[int, Any]]:
        return [(ns, m) for t, ns, m in self.messages if t == topic]

    def close(self) -> None:
        self.ws.close()


def mcap_messages(path: Path) -> dict[str, list[tuple[int, Any]]]:
    """Every message of an MCAP file by topic, decoded with the schema the file carries."""
    out: dict[str, list[tuple[int, Any]]] = {}
    decoders: dict[int, Any] = {}
    with open(path, "rb") as fh:
        reader = make_reader(fh)
        for schema, channel, message in reader.iter_messages():
            if channel.id not in decoders:
                decoders[channel.id] = decoder(channel.message_encoding, schema.name, schema.data)
            out.setdefault(channel.topic, []).append((message.log_time, decoders[channel.id](message.data)))
    return out


def _rotation(x: float, y: float, z: float, w: float) -> np.ndarray:
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def _matrix(translation: Any, rotation: Any) -> np.ndarray:
    """4x4 of a foxglove Vector3 (or Point) and Quaternion."""
    t = np.eye(4)
    t[:3, :3] = _rotation(rotation.x, rotation.y, rotation.z, rotation.w)
    t[:3, 3] = [translation.x, translation.y, translation.z]
    return t


def world_frames(tf: Any) -> dict[str, np.ndarray]:
    """T_world_frame of every frame of a foxglove.FrameTransforms, composed along its tree."""
    parent = {
        t.child_frame_id: (t.parent_frame_id, _matrix(t.translation, t.rotation)) for t in tf.transforms
    }
    out: dict[str, np.ndarray] = {"world": np.eye(4)}

    def resolve(frame: str) -> np.ndarray:
        if frame not in out:
            p, t = parent[frame]
            out[frame] = resolve(p) @ t
        return out[frame]

    for frame in parent:
        resolve(frame)
    return out


def check_scene(tf: Any, hand: Any, sd: Any, state: dict[str, Any]) -> None:
    """The scene of one update agrees with the planner's FK and object model at the drawn state."""
    links = {e.id: e for e in hand.entities}
    assert sorted(links) == sorted(f"hand/{link}" for link in HAND.links)
    assert len(links) == 21  # the palm and the 20 links below it
    for link in HAND.links:
        e = links[f"hand/{link}"]
        assert e.frame_id == link and e.frame_locked
        assert len(e.cubes) + len(e.spheres) + len(e.cylinders) >= 1
    frames = world_frames(tf)
    assert set(HAND.links) | {"screwdriver"} <= set(frames)
    q = torch.tensor(state["position"], dtype=torch.float64)
    tips = FK.fingertip_positions(q).numpy()
    for k, tip in enumerate(HAND.tip_links):
        np.testing.assert_allclose(frames[tip][:3, 3], tips[k], atol=1e-9)
    # the screwdriver: at the object model's pivot, turned by the measured quaternion
    sdf = frames["screwdriver"]
    np.testing.assert_allclose(sdf[:3, 3], CFG["scene"]["screwdriver"]["pivot_pos"], atol=1e-9)
    quat = np.asarray(state["object_orientation"])
    np.testing.assert_allclose(sdf[:3, :3], _rotation(*(quat / np.linalg.norm(quat))), atol=1e-9)
    (ent,) = sd.entities
    assert ent.frame_id == "screwdriver" and len(ent.cylinders) == 3


def one_update(msgs: dict[str, list[tuple[int, Any]]]) -> tuple[Any, Any, Any, dict[str, Any]]:
    """The tf, hand, screwdriver and state messages of the newest update all four channels share."""
    by_time = [{ns: m for ns, m in msgs.get(CHANNELS[k], [])} for k in ("tf", "hand", "screwdriver", "state")]
    common = set(by_time[0]).intersection(*by_time[1:])
    assert common, {k: len(v) for k, v in msgs.items()}
    ns = max(common)
    tf, hand, sd, state = (d[ns] for d in by_time)
    return tf, hand, sd, state


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class ViewProcess:
    """``avo view`` as a process, its output lines collected by a thread."""

    def __init__(self, *args: str) -> None:
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "avo_core.cli", "view", *args],
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        self.lines: list[str] = []
        threading.Thread(
            target=lambda: [self.lines.append(ln.rstrip()) for ln in self.proc.stdout], daemon=True
        ).start()

    def url(self, timeout: float = 240.0) -> str:  # the start imports torch: 30 s at load 30
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            for ln in self.lines:
                if "ws://" in ln:
                    return ln[ln.index("ws://") :].split()[0].rstrip(":")
            assert self.proc.poll() is None, "\n".join(self.lines)
            time.sleep(0.05)
        raise AssertionError("no URL printed:\n" + "\n".join(self.lines))

    def stop(self) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
        try:
            return self.proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            raise


# -------------------------------------------------------------------------------------- tests
@pytest.mark.slow
def test_view_beside_the_sim_graph_websocket_and_mcap(graph, tmp_path: Path) -> None:
    params = tmp_path / "small.yaml"
    params.write_text(SMALL)
    mcap = tmp_path / "scene.mcap"
    with launched_sim(params) as (_proc, lines):
        view = ViewProcess("--port", "0", "--mcap", str(mcap), "--params", str(params), "--timeout", "1")
        client = None
        try:
            client = FoxgloveWsClient(view.url())

            # the measured hand and screwdriver: every channel of one update
            def have_update() -> bool:
                return all(client.of(CHANNELS[k]) for k in ("tf", "hand", "screwdriver", "state"))

            assert client.pump(have_update, timeout=120), "\n".join(view.lines + lines[-30:])
            assert {ch["topic"] for ch in client.channels.values()} == set(CHANNELS.values())
            live = {k: client.of(CHANNELS[k]) for k in ("tf", "hand", "screwdriver", "state")}
            tf, hand, sd, state = one_update({CHANNELS[k]: v for k, v in live.items()})
            check_scene(tf, hand, sd, state)
            assert len(state["position"]) == 16

            # a task: the contact mode, the events and the plan's fingertip paths arrive
            io = graph.node("test_view")
            start = io.create_client(Trigger, CFG["ros"]["services"]["task_start"])
            assert graph.spin_until(start.service_is_ready, timeout=30)
            ok = False
            for _ in range(30):  # the start needs a valid state; the view may see the graph first
                fut = start.call_async(Trigger.Request())
                assert graph.spin_until(fut.done, timeout=10)
                if fut.result().success:
                    ok = True
                    break
                client.pump(lambda: False, timeout=1.0)
            assert ok, fut.result().message
            assert client.pump(lambda: bool(client.of(CHANNELS["plan"])), timeout=120), "\n".join(lines[-30:])
            _, plan = client.of(CHANNELS["plan"])[-1]
            ents = {e.id: e for e in plan.entities}
            assert len(ents["plan/best"].lines) == 4  # one path per fingertip
            assert len(ents["plan/particles"].lines) == 4 * 3  # every particle's (num_particles: 3)
            # the task opens with pregrasp; on a fast machine the sequencer may be past it by now
            modes = [m for _, m in client.of(CHANNELS["contact_mode"])]
            assert modes and modes[0]["subtask"] == "pregrasp", modes
            indices = [m["subtask_index"] for m in modes]
            assert indices == sorted(indices), indices
            assert any("STARTED" in m.message for _, m in client.of(CHANNELS["events"]))
        finally:
            if client is not None:
                client.close()
            assert view.stop() == 0, "\n".join(view.lines)
    # the MCAP file: the same channels, readable by an independent reader
    recorded = mcap_messages(mcap)
    assert set(CHANNELS.values()) <= set(recorded), sorted(recorded)
    check_scene(*one_update(recorded))
    _, plan = recorded[CHANNELS["plan"]][-1]
    assert {e.id for e in plan.entities} >= {"plan/best", "plan/particles", "plan/forces", "plan/cap"}


def _plan_message(q: np.ndarray, particles: np.ndarray, forces: np.ndarray) -> Plan:
    msg = Plan()
    msg.header.frame_id = "world"
    msg.subtask, msg.step = "turn", 2
    msg.joints.joint_names = list(JOINT_NAMES)
    for row in q:
        p = JointTrajectoryPoint()
        p.positions = [float(v) for v in row]
        msg.joints.points.append(p)
    msg.object_euler = np.zeros(3 * q.shape[0]).tolist()
    msg.contact_forces = forces.reshape(-1).tolist()
    msg.particle_joints = particles.reshape(-1).tolist()
    return msg


def test_plan_drawing_every_particle_and_the_force_arrows(tmp_path: Path) -> None:
    import foxglove

    rng = np.random.default_rng(1)
    nominal = np.asarray(CFG["scene"]["hand"]["nominal_grasp"])
    T, N = 5, 4
    q = nominal + 0.05 * rng.standard_normal((T, 16))
    particles = nominal + 0.05 * rng.standard_normal((N, T, 16))
    forces = rng.standard_normal((T, 3, 3))
    forces[:, 0] = 0.0  # the index finger regrasps: no force, no arrow
    mode = ContactMode()
    mode.finger_names, mode.in_contact = ["index", "middle", "thumb"], [False, True, True]
    mode.subtask, mode.step, mode.horizon = "turn", 2, 10
    event = TaskEvent()
    event.event, event.subtask, event.detail = TaskEvent.DROPPED, "turn", "tilt 0.6 rad"

    context = foxglove.Context()
    path = tmp_path / "plan.mcap"
    writer = SceneWriter(CFG, ViewSettings.from_config(CFG), context)
    with foxglove.open_mcap(path, context=context):
        writer.contact_mode(mode, 1_000)
        writer.plan(_plan_message(q, particles, forces), 2_000)
        writer.event(event, 3_000)
    msgs = mcap_messages(path)
    ((_, plan),) = msgs[CHANNELS["plan"]]
    ents = {e.id: e for e in plan.entities}
    best_tips = FK.fingertip_positions(torch.as_tensor(q)).numpy()  # (T, 4, 3)
    for f, line in enumerate(ents["plan/best"].lines):
        np.testing.assert_allclose([[p.x, p.y, p.z] for p in line.points], best_tips[:, f], atol=1e-9)
    part_tips = FK.fingertip_positions(torch.as_tensor(particles)).numpy()  # (N, T, 4, 3)
    lines = ents["plan/particles"].lines
    assert len(lines) == N * 4
    for n in range(N):
        for f in range(4):
            pts = [[p.x, p.y, p.z] for p in lines[4 * n + f].points]
            np.testing.assert_allclose(pts, part_tips[n, :, f], atol=1e-9)
    arrows = ents["plan/forces"].arrows
    assert len(arrows) == 2 * T  # middle and thumb at every knot
    scale = CFG["ros"]["view"]["force_scale_m_per_n"]
    for k, a in enumerate(arrows):
        j, t = 1 + k // T, k % T
        finger = ("index", "middle", "ring", "thumb").index(mode.finger_names[j])
        np.testing.assert_allclose(
            [a.pose.position.x, a.pose.position.y, a.pose.position.z], best_tips[t, finger], atol=1e-9
        )
        r = _matrix(a.pose.position, a.pose.orientation)[:3, 0]  # the arrow points along its +x
        np.testing.assert_allclose(r, forces[t, j] / np.linalg.norm(forces[t, j]), atol=1e-9)
        assert abs(a.shaft_length + a.head_length - scale * np.linalg.norm(forces[t, j])) < 1e-9
    (_, contact), (_, after) = msgs[CHANNELS["contact"]]
    markers = {e.id: e for e in contact.entities}
    assert markers["contact/index"].frame_id == "index_tip" and markers["contact/thumb"].frame_locked
    assert "in contact middle, thumb" in markers["contact/caption"].texts[0].text
    assert "DROPPED turn" in {e.id: e for e in after.entities}["contact/caption"].texts[0].text
    ((_, log),) = msgs[CHANNELS["events"]]
    assert "DROPPED" in log.message and "tilt 0.6 rad" in log.message


def test_view_without_a_graph_names_the_topics_it_waits_for(monkeypatch, capsys) -> None:
    monkeypatch.setenv("ROS_DOMAIN_ID", str(201 + int(time.time()) % 30))  # a domain with no graph
    assert avo(["view", "--port", "0", "--duration", "1.5", "--timeout", "0.5"]) == 1
    cap = capsys.readouterr()
    for key in ("state", "plan", "contact_mode", "events"):
        assert CFG["ros"]["topics"][key] in cap.out
    assert "waiting for topics with no publisher yet" in cap.out
    assert "no graph is running" in cap.err and "avo launch sim" in cap.err


def test_view_port_in_use_names_it(capsys) -> None:
    port = free_port()
    with socket.socket() as s:
        s.bind(("127.0.0.1", port))
        s.listen()
        assert avo(["view", "--port", str(port), "--duration", "1"]) == 1
    err = capsys.readouterr().err
    assert f"port {port} on 127.0.0.1 is in use" in err and "--port" in err


def test_view_bad_mcap_path(tmp_path: Path, capsys) -> None:
    existing = tmp_path / "x.mcap"
    existing.write_bytes(b"")
    assert avo(["view", "--mcap", str(existing), "--duration", "1"]) == 2
    assert "exists; choose a new file" in capsys.readouterr().err
    assert avo(["view", "--no-server", "--duration", "1"]) == 2
    assert "--no-server without --mcap" in capsys.readouterr().err
