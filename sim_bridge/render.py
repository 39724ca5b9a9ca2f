"""Videos of rollouts from pybullet's offscreen renderer (``avo render``, evaluation).

``render_rollout(cfg, "out.gif", seed=3, actions=A)`` resets a world with the seed, executes
the joint targets ``A`` (T, 16) one action each (or holds the reset grasp), and writes the
frames, sampled at ``sim.render.fps`` of simulated time, as a GIF (or MP4 when the
``imageio-ffmpeg`` package is installed). The simulation is deterministic, so the seed and
the executed actions of an evaluation trial reproduce the trial.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import imageio.v2 as imageio
import numpy as np

from sim_bridge.env import Observation, ScrewdriverEnv


def load_actions(path: str | Path) -> np.ndarray:
    """Joint targets (T, 16) from a ``.npy`` array or a ``.json`` list of 16-lists
    (or ``{"actions": [...]}``)."""
    path = Path(path)
    if path.suffix not in (".npy", ".json"):
        raise ValueError(f"--actions {path}: actions must be a .npy or .json file, got '{path.suffix}'")
    if not path.is_file():
        raise ValueError(f"--actions {path}: no such file")
    numeric = (
        f"--actions {path}: not a numeric (T, 16) array of joint targets (a float array saved by "
        "numpy.save, or a JSON list of 16-number lists)"
    )
    try:
        if path.suffix == ".npy":
            data: Any = np.load(path, allow_pickle=False)
        else:
            data = json.loads(path.read_text(encoding="utf-8"))
    except json.JSONDecodeError as exc:
        raise ValueError(f"--actions {path}: not valid JSON ({exc.msg}, line {exc.lineno})") from None
    except UnicodeDecodeError:
        raise ValueError(f"--actions {path}: not a UTF-8 JSON text file") from None
    except (ValueError, EOFError) as exc:  # not an .npy file (or empty), or an array of Python objects
        raise ValueError(f"{numeric}: {exc or type(exc).__name__}") from None
    if isinstance(data, dict):
        if "actions" not in data:
            raise ValueError(f"--actions {path}: a JSON object needs an 'actions' key with a (T, 16) list")
        data = data["actions"]
    try:
        arr = np.asarray(data, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{numeric}: {exc}") from None
    if arr.ndim != 2 or arr.shape[1] != 16 or len(arr) == 0:
        raise ValueError(
            f"{path}: actions have shape {arr.shape}, expected (T, 16) joint targets with T >= 1"
        )
    return arr


def check_video_path(out: str | Path) -> Path:
    """``out`` if a video can be written there (.gif, or .mp4 with imageio-ffmpeg), else a
    ValueError saying why: checked before anything is simulated. Makes its folder."""
    out = Path(out)
    if out.suffix not in (".gif", ".mp4"):
        raise ValueError(f"--out {out}: the video must end in .gif or .mp4")
    if out.is_dir():
        raise ValueError(f"--out {out} is a directory; give a file name ending in {out.suffix}")
    if out.suffix == ".mp4":
        try:
            import imageio_ffmpeg  # noqa: F401
        except ImportError:
            raise ValueError(
                f"--out {out}: writing .mp4 needs the imageio-ffmpeg package; or write a .gif"
            ) from None
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
    except (FileExistsError, NotADirectoryError):
        raise ValueError(f"--out {out}: a part of its folder {out.parent} is a file, not a folder") from None
    return out


def render_rollout(
    cfg: dict[str, Any],
    out: str | Path,
    seed: int = 0,
    actions: Sequence[Sequence[float]] | np.ndarray | None = None,
    width: int | None = None,
    height: int | None = None,
) -> tuple[Path, list[Observation]]:
    """Render one rollout to ``out`` (.gif or .mp4); returns the path and the observations
    (reset first, then one per action). ``actions=None`` holds the reset grasp for
    ``sim.render.hold_actions`` actions."""
    out = check_video_path(out)
    rc = cfg["sim"]["render"]
    fps = float(rc["fps"])
    if not fps > 0:
        raise ValueError(f"sim.render.fps must be > 0, got {rc['fps']}")
    frames: list[np.ndarray] = []
    with ScrewdriverEnv(cfg) as env:
        if actions is not None:
            acts = np.asarray(actions, dtype=float)
            if acts.ndim != 2 or acts.shape[1] != 16:
                raise ValueError(f"actions have shape {acts.shape}, expected (T, 16)")
            for k, a in enumerate(acts):  # refuse before rendering anything
                try:
                    env.check_target(a)
                except ValueError as exc:
                    raise ValueError(f"action {k}: {exc}") from None
        obs = [env.reset(seed=seed)]
        every = max(1, round(1.0 / (fps * env.dt)))

        def grab(e: ScrewdriverEnv) -> None:
            if e.steps % every == 0:
                frames.append(e.render(width, height))

        frames.append(env.render(width, height))
        targets = acts if actions is not None else [obs[0].q_target] * int(rc["hold_actions"])
        for a in targets:
            obs.append(env.step(a, on_substep=grab))
    out.parent.mkdir(parents=True, exist_ok=True)
    if out.suffix == ".gif":
        imageio.mimsave(out, frames, duration=1000.0 / fps, loop=0)
    else:
        try:
            imageio.mimsave(out, frames, fps=fps)
        except (ImportError, ValueError, RuntimeError) as exc:
            raise RuntimeError(
                f"writing {out} needs the imageio-ffmpeg package ({exc}); or write a .gif"
            ) from exc
    return out, obs
