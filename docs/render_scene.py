"""Draw one moment of an ``avo view --mcap FILE`` recording with matplotlib (not Foxglove).

Reads the MCAP file with the ``mcap`` package, decodes the scene channels with the protobuf
schemas the file carries, and draws what Foxglove's 3D panel would show at the last plan: the
hand's link shapes placed by ``/avo/scene/tf``, the screwdriver's cylinders, the best plan's
fingertip paths, every particle's, the planned contact forces and the caption.

    python docs/render_scene.py scene.mcap docs/view_scene.png

This is a stand-in for a screenshot of the Foxglove app (which cannot run here), drawn from the
same messages a Foxglove client receives.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory  # noqa: E402
from mcap.reader import make_reader  # noqa: E402


def _decoder(encoding: str, name: str, data: bytes) -> Any:
    if encoding == "json":
        return lambda raw: json.loads(bytes(raw))
    pool = descriptor_pool.DescriptorPool()
    files = list(descriptor_pb2.FileDescriptorSet.FromString(data).file)
    while files:
        for f in list(files):
            try:
                pool.Add(f)
                files.remove(f)
            except TypeError:  # a dependency not added yet
                continue
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(name)).FromString


def read(path: Path) -> dict[str, list[tuple[int, Any]]]:
    out: dict[str, list[tuple[int, Any]]] = {}
    decoders: dict[int, Any] = {}
    with open(path, "rb") as fh:
        for schema, channel, msg in make_reader(fh).iter_messages():
            if channel.id not in decoders:
                decoders[channel.id] = _decoder(channel.message_encoding, schema.name, schema.data)
            out.setdefault(channel.topic, []).append((msg.log_time, decoders[channel.id](msg.data)))
    return out


def _rot(q: Any) -> np.ndarray:
    x, y, z, w = q.x, q.y, q.z, q.w
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def _tf(pose_or_tf: Any, translation: str = "position", rotation: str = "orientation") -> np.ndarray:
    t = np.eye(4)
    p, r = getattr(pose_or_tf, translation), getattr(pose_or_tf, rotation)
    t[:3, :3], t[:3, 3] = _rot(r), [p.x, p.y, p.z]
    return t


def frames(tf: Any) -> dict[str, np.ndarray]:
    parent = {t.child_frame_id: (t.parent_frame_id, _tf(t, "translation", "rotation")) for t in tf.transforms}
    out = {"world": np.eye(4)}

    def get(f: str) -> np.ndarray:
        if f not in out:
            p, t = parent[f]
            out[f] = get(p) @ t
        return out[f]

    for f in parent:
        get(f)
    return out


def _color(c: Any) -> tuple[float, float, float, float]:
    return (c.r, c.g, c.b, max(c.a, 0.05))


def _box(ax: Any, t: np.ndarray, size: Any, color: Any) -> None:
    s = np.array([size.x, size.y, size.z]) / 2
    corners = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)]) * s
    w = corners @ t[:3, :3].T + t[:3, 3]
    for a in range(8):
        for b in range(a + 1, 8):
            if bin(a ^ b).count("1") == 1:
                ax.plot(*w[[a, b]].T, color=color, lw=0.8)


def _cylinder(ax: Any, t: np.ndarray, size: Any, color: Any) -> None:
    a = np.linspace(0, 2 * np.pi, 25)
    for z in (-size.z / 2, size.z / 2):
        ring = np.stack([size.x / 2 * np.cos(a), size.y / 2 * np.sin(a), np.full_like(a, z)], -1)
        ax.plot(*(ring @ t[:3, :3].T + t[:3, 3]).T, color=color, lw=0.8)
    for k in range(0, 25, 6):
        seg = np.array(
            [[size.x / 2 * np.cos(a[k]), size.y / 2 * np.sin(a[k]), z] for z in (-size.z / 2, size.z / 2)]
        )
        ax.plot(*(seg @ t[:3, :3].T + t[:3, 3]).T, color=color, lw=0.8)


def _entity(ax: Any, e: Any, where: dict[str, np.ndarray]) -> None:
    base = where[e.frame_id]
    for c in e.cubes:
        _box(ax, base @ _tf(c.pose), c.size, _color(c.color))
    for c in e.spheres:
        _cylinder(ax, base @ _tf(c.pose), c.size, _color(c.color))
    for c in e.cylinders:
        _cylinder(ax, base @ _tf(c.pose), c.size, _color(c.color))
    for ln in e.lines:
        pts = np.array([[p.x, p.y, p.z] for p in ln.points])
        if len(pts):
            ax.plot(
                *(pts @ base[:3, :3].T + base[:3, 3]).T, color=_color(ln.color), lw=0.6 + 400 * ln.thickness
            )
    for a in e.arrows:
        t = base @ _tf(a.pose)
        d = t[:3, 0] * (a.shaft_length + a.head_length)
        ax.quiver(*t[:3, 3], *d, color=_color(a.color), arrow_length_ratio=0.3, lw=1.2)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("mcap", type=Path)
    ap.add_argument("png", type=Path)
    args = ap.parse_args()
    msgs = read(args.mcap)
    plan_ns, plan = msgs["/avo/scene/plan"][-1]

    def at(topic: str) -> Any:  # the newest message of a channel at or before the plan
        before = [m for ns, m in msgs.get(topic, []) if ns <= plan_ns] or [m for _, m in msgs[topic][:1]]
        return before[-1]

    where = frames(at("/avo/scene/tf"))
    fig = plt.figure(figsize=(7, 7))
    ax = fig.add_subplot(projection="3d")
    for topic in ("/avo/scene/hand", "/avo/scene/screwdriver", "/avo/scene/contact"):
        for e in at(topic).entities:
            _entity(ax, e, where)
    for e in plan.entities:
        _entity(ax, e, where)
    caption = [t.text for e in at("/avo/scene/contact").entities for t in e.texts]
    ax.set_title("avo view scene (matplotlib, not a Foxglove screenshot)\n" + " | ".join(caption), fontsize=8)
    centre = where["screwdriver"][:3, 3] + np.array([0.0, 0.0, 0.12])
    for set_lim, c in zip((ax.set_xlim, ax.set_ylim, ax.set_zlim), centre, strict=True):
        set_lim(c - 0.12, c + 0.12)
    ax.set_box_aspect((1, 1, 1))
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_zlabel("z (m)")
    ax.view_init(elev=20, azim=-60)
    fig.savefig(args.png, dpi=110, bbox_inches="tight")
    print(f"wrote {args.png}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
