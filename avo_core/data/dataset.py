"""The data-collection dataset (docs/FORMULATION.md section 7): per-sub-task trajectories, rho labels.

A dataset is a directory::

    DIR/manifest.json        what made it and which shards are complete
    DIR/shard_00000.npz      one batch of trials (one shard per batch of worlds)
    DIR/shard_00001.npz
    ...

Trial ``k`` of a collection with ``--seed S`` uses seed ``S + k`` (the seed fixes the start
state, as in ``avo evaluate``); shard ``i`` holds trials ``i * batch .. (i + 1) * batch - 1``.

Shard format (``FORMAT`` / ``VERSION``): a NumPy ``.npz`` archive, readable with
``np.load(path, allow_pickle=False)``. ``B`` trials, ``A_s`` executed actions of sub-task ``s``
(1 for the pregrasp, which executes only its final configuration; else its horizon ``H_s``),
``nv_s`` knot-vector size of sub-task ``s`` (``avo_core.task.KnotLayout``):

    meta                     0-d str: JSON {format, version, index, seeds, config_hash, subtasks:
                             [{name, horizon, actions, knot_dim, mode}], rho_max, wall_s, worker,
                             plans (only with value.collect.store_plans)}
    seeds                    (B,) int64
    final_euler, goal_euler  (B, 3) object XYZ Euler angles at the end of the WHOLE task and the
                             last sub-task's goal (yaw unwrapped)
    rho                      (B,) min(|final_euler - goal_euler|^2, rho_max), rad^2 (the label of
                             every state of every sub-task of the trial)
    angle, yaw_turned        (B,) rad: the evaluation metrics of the trial
    dropped                  (B,) bool: the drop criterion of docs/FORMULATION.md section 9
    pregrasp_ok              (B,) bool: after the pregrasp every grasp fingertip was within
                             value.collect.pregrasp_check.max_tip_distance of the surface and the
                             tilt below its max_tilt (trials failing it are kept but flagged)
    max_tilt                 (B,) rad, final_tip_distance (B, 4) m (index, middle, ring, thumb)
    tip_distance, tilt       (B, 1 + sum_s A_s, 4) and (B, 1 + sum_s A_s): after the reset and
                             after every executed action
    <s>/states               (B, A_s + 1, 15) measured planner states, the sub-task's start first
    <s>/targets              (B, A_s, 16) joint targets sent
    <s>/plan                 only with value.collect.store_plans, for a sub-task of A_s > 1 (regrasp, turn):
                             int16 (B, sum_k (H_s - k), 27), every planner step's best plan (knot
                             states and joint steps) in fixed point; meta ``plans`` gives its
                             encoding, version and resolution. Layout, error bound and reader:
                             avo_core/data/plans.py (shards before it held <s>/planned and
                             <s>/plan_knots in float32, ~43 kB per trial; these ~5.4 kB)
    <s>/zeta                 (B,) the yaw at the sub-task's start (the turn's zeta; a value
                             function of a mode with value.modes.<mode>.zeta_dim = 0 ignores it)
    <s>/violation            (B, A_s) constraint violation of the executed best particle
    <s>/iterations           (A_s,) int, <s>/plan_s (A_s,) s: solver iterations and batch planning time

Value-function convention: state ``<s>/states[:, i]`` for ``i = 1..H_s`` (the state reached by
the i-th action) has knot index ``t = i - 1``: the index of the same state as knot ``t`` of the
plan made at the sub-task's first step. At planner step k, plan knot j therefore has t = k + j,
which is ``ValueCost(knot_start=k)``. The start state (i = 0) is fixed data, not a knot.

Shards are written to a temporary name and renamed, so a file under a shard's name is either
complete or absent; :func:`read_shard` still checks every array's CRC and the metadata, so a
file damaged later (a cut copy) is rejected and redone on resume, never mistaken for data.

Value extracts (``avo data-extract DIR``): git holds what fits of a large dataset (the manifest
lists every shard). What the value functions learn from is a seventh of a shard, so for the
shards git does not hold in full, ``DIR/values/values_IIIII.npz`` keeps it: the per-trial arrays
of ``TRIAL_KEYS`` as stored and every sub-task's ``<s>/states`` in float32 and ``<s>/zeta``
(format ``VALUES_FORMAT``; meta: index, seeds, config_hash, source (the shard's file name),
source_sha256). ``DIR/values/index.json`` lists each extract with its own SHA-256 and its
source shard's. :func:`load_subtask` (``avo train``, ``avo learning-curve``) reads a shard where
it is here and its extract where it is not, if the extract was made from the very file the
manifest lists (same SHA-256). Lossless for the value functions: they read the states in float32
(``avo_core.value.train``), and float32(float64(x)) of a float32 x is x. The diffusion model
needs the plans and targets, so it reads only whole shards (:func:`complete_shards`).
"""

from __future__ import annotations

import hashlib
import json
import os
import zipfile
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

FORMAT = "avo-dataset"
VERSION = 1
MANIFEST = "manifest.json"
SHARD_PATTERN = "shard_{:05d}.npz"

# Value extracts (see "Value extracts" below): DIR/values/values_00221.npz and DIR/values/index.json.
VALUES_DIR = "values"
VALUES_INDEX = "index.json"
VALUES_FORMAT = "avo-dataset-values"
VALUES_VERSION = 1
VALUES_PATTERN = "values_{:05d}.npz"
# The per-trial arrays an extract copies as they are (the labels and the filters of the value data).
TRIAL_KEYS = ("seeds", "rho", "final_euler", "goal_euler", "dropped", "pregrasp_ok")


class DatasetError(ValueError):
    """A dataset directory or shard is missing, damaged, or not what the caller expects."""


def shard_name(index: int) -> str:
    return SHARD_PATTERN.format(int(index))


def rho_labels(final_euler: np.ndarray, goal_euler: np.ndarray, rho_max: float) -> np.ndarray:
    """rho = min(|o_T - o_g|^2, rho_max): final (B, 3), goal (B, 3) XYZ Euler angles -> (B,)."""
    final = np.asarray(final_euler, dtype=np.float64)
    goal = np.asarray(goal_euler, dtype=np.float64)
    if final.shape != goal.shape or final.ndim != 2 or final.shape[-1] != 3:
        raise ValueError(f"rho_labels: final and goal must both be (B, 3), got {final.shape}, {goal.shape}")
    if not rho_max > 0:
        raise ValueError(f"rho_labels: rho_max must be > 0, got {rho_max}")
    return np.minimum(((final - goal) ** 2).sum(-1), float(rho_max))


# ---------------------------------------------------------------------- shards
def write_shard(path: str | Path, arrays: Mapping[str, np.ndarray], meta: Mapping[str, Any]) -> Path:
    """Write a shard atomically: a temporary file in the same directory, fsync, rename."""
    path = Path(path)
    if "meta" in arrays:
        raise ValueError("write_shard: 'meta' is reserved for the metadata")
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        with open(tmp, "wb") as fh:
            payload: dict[str, Any] = {"meta": np.array(json.dumps(dict(meta))), **arrays}
            np.savez_compressed(fh, **payload)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    return path


@dataclass
class Shard:
    path: Path
    meta: dict[str, Any]
    arrays: dict[str, np.ndarray]

    @property
    def seeds(self) -> list[int]:
        return [int(s) for s in self.arrays["seeds"]]

    def subtask(self, name: str, key: str) -> np.ndarray:
        full = f"{name}/{key}"
        if full not in self.arrays:
            have = sorted({k.split("/")[0] for k in self.arrays if "/" in k})
            raise DatasetError(f"{self.path}: no '{full}'; sub-tasks in this shard: {', '.join(have)}")
        return self.arrays[full]


def read_shard(
    path: str | Path,
    keys: Sequence[str] | None = None,
    expect_seeds: Sequence[int] | None = None,
    expect_config_hash: str | None = None,
    optional: Sequence[str] = (),
    kind: tuple[str, int] = (FORMAT, VERSION),
) -> Shard:
    """Read (and CRC-check) a shard; ``keys`` limits the arrays loaded (None: all), each required;
    ``optional`` names more to load where the file has them; ``kind`` is the (format, version) the
    file must have (a value extract's: ``(VALUES_FORMAT, VALUES_VERSION)``).

    Raises DatasetError naming the file when it is unreadable, of another format or version,
    or holds other seeds / another configuration than expected.
    """
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as npz:
            meta = json.loads(str(npz["meta"].item()))
            names = set(keys or ()) | set(optional) | {"seeds"}
            wanted = npz.files if keys is None else [k for k in npz.files if k in names]
            arrays = {k: npz[k] for k in wanted if k != "meta"}
    except FileNotFoundError:
        raise DatasetError(f"{path}: shard not found") from None
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile, json.JSONDecodeError) as exc:
        raise DatasetError(f"{path}: damaged or not a shard ({type(exc).__name__}: {exc})") from None
    if (meta.get("format"), meta.get("version")) != tuple(kind):
        raise DatasetError(
            f"{path}: format {meta.get('format')!r} version {meta.get('version')!r}; this code reads "
            f"{kind[0]!r} version {kind[1]} here"
        )
    if keys is not None:
        missing = sorted(set(keys) - set(arrays))
        if missing:
            raise DatasetError(f"{path}: missing arrays {missing}")
    shard = Shard(path, meta, arrays)
    if expect_seeds is not None and shard.seeds != [int(s) for s in expect_seeds]:
        raise DatasetError(f"{path}: holds seeds {shard.seeds[:4]}..., expected {list(expect_seeds)[:4]}...")
    if expect_config_hash is not None and meta.get("config_hash") != expect_config_hash:
        raise DatasetError(
            f"{path}: made with config {meta.get('config_hash')}, expected {expect_config_hash}"
        )
    return shard


# ---------------------------------------------------------------------- manifest
def write_json_atomic(path: str | Path, data: Any) -> Path:
    """Write JSON to a temporary file beside ``path`` and rename it, so a reader sees the old file
    or the new one, never a part (the manifest, the extracts' index, the protocol's record)."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    tmp.write_text(json.dumps(data, indent=1, default=str) + "\n", encoding="utf-8")
    os.replace(tmp, path)
    return path


def write_manifest(out_dir: str | Path, manifest: Mapping[str, Any]) -> Path:
    return write_json_atomic(Path(out_dir) / MANIFEST, dict(manifest))


def read_manifest(data_dir: str | Path) -> dict[str, Any]:
    path = Path(data_dir) / MANIFEST
    if path.exists() and not path.is_file():
        raise DatasetError(f"{path}: the dataset manifest should be a JSON file, and this is not a file")
    if not path.is_file():
        raise DatasetError(
            f"{path}: no dataset manifest here; make a dataset with `avo collect --out {data_dir}`"
        )
    try:
        manifest = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError) as exc:
        raise DatasetError(f"{path}: unreadable manifest ({exc})") from None
    except UnicodeDecodeError:
        raise DatasetError(f"{path}: unreadable manifest (not UTF-8 JSON text)") from None
    if not isinstance(manifest, dict):
        raise DatasetError(f"{path}: unreadable manifest (a JSON object was expected)")
    if manifest.get("format") != FORMAT or manifest.get("version") != VERSION:
        raise DatasetError(
            f"{path}: format {manifest.get('format')!r} version {manifest.get('version')!r}; this code reads "
            f"{FORMAT!r} version {VERSION}"
        )
    return manifest


# ---------------------------------------------------------------------- reading trajectories
@dataclass
class SubtaskTrajectories:
    """One sub-task's executed trajectories over the trials of a dataset (n trials).

    states (n, A + 1, 15), zeta (n,), rho (n,), seeds (n,), dropped (n,), pregrasp_ok (n,).
    """

    name: str
    states: np.ndarray
    zeta: np.ndarray
    rho: np.ndarray
    seeds: np.ndarray
    dropped: np.ndarray
    pregrasp_ok: np.ndarray

    def __len__(self) -> int:
        return int(self.states.shape[0])

    def select(self, mask: np.ndarray) -> SubtaskTrajectories:
        m = np.asarray(mask)
        return SubtaskTrajectories(
            self.name,
            self.states[m],
            self.zeta[m],
            self.rho[m],
            self.seeds[m],
            self.dropped[m],
            self.pregrasp_ok[m],
        )

    def samples(self, zeta_dim: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Every (state, t) of every trajectory, with the value convention of the module docstring.

        -> states (K, 15), knots (K,), zeta (K, zeta_dim), targets rho (K,), trajectory index (K,),
        K = n * A (the start state of each trajectory is not a sample).
        """
        n, a1, s = self.states.shape
        a = a1 - 1
        states = self.states[:, 1:].reshape(n * a, s)
        knots = np.tile(np.arange(a, dtype=np.float64), n)
        if zeta_dim not in (0, 1):
            raise ValueError(f"zeta_dim must be 0 or 1 (the sub-task's start yaw), got {zeta_dim}")
        zeta = np.repeat(self.zeta, a).reshape(n * a, 1)[:, :zeta_dim]
        targets = np.repeat(self.rho, a)
        traj = np.repeat(np.arange(n), a)
        return states, knots, zeta, targets, traj


def file_sha256(path: str | Path) -> str:
    """The SHA-256 of a file's bytes, hex: what a manifest's shard entry records (``sha256``)."""
    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def resume_command(manifest: Mapping[str, Any], data_dir: str | Path) -> str:
    """The ``avo collect`` call that makes the shards of ``manifest`` that ``data_dir`` lacks."""
    parts = ["avo collect", f"--trials {manifest.get('trials')}", f"--seed {manifest.get('seed')}"]
    if manifest.get("batch") is not None:
        parts.append(f"--batch {manifest.get('batch')}")
    return " ".join([*parts, f"--out {data_dir}", "--ray"])


@dataclass
class DatasetCheck:
    """What :func:`check_dataset` found: the manifest's shard entries by what is on disk."""

    manifest: dict[str, Any]
    verified: list[str]  # present, checksum (where recorded) and every array's CRC good
    unrecorded: list[str]  # present and readable, but the entry records no checksum
    absent: list[str]  # listed but not on disk (a partial copy: regenerate them)
    damaged: dict[str, str]  # name -> what is wrong (checksum, CRC, seeds)
    extracted: list[str] = field(default_factory=list)  # absent, but its value extract is here and good

    @property
    def trials_listed(self) -> int:
        return sum(int(e["trials"]) for e in self.manifest.get("shards", []))

    @property
    def ok(self) -> bool:
        return not self.absent and not self.damaged


def check_dataset(data_dir: str | Path) -> DatasetCheck:
    """Check every shard a manifest lists: on disk, its SHA-256 as recorded, its arrays' CRCs and
    seeds as listed. A dataset may be held in part (git holds what fits, the manifest lists all)."""
    manifest = read_manifest(data_dir)
    found = DatasetCheck(manifest, [], [], [], {})
    extracts = usable_extracts(data_dir, manifest, verify=True)
    for entry in sorted(manifest.get("shards", []), key=lambda e: e["index"]):
        path = Path(data_dir) / entry["file"]
        if not path.is_file():
            found.absent.append(entry["file"])
            if int(entry["index"]) in extracts:
                found.extracted.append(entry["file"])
            continue
        want = entry.get("sha256")
        if want is not None and file_sha256(path) != want:
            found.damaged[entry["file"]] = f"SHA-256 is not the manifest's {want[:12]}..."
            continue
        seeds = list(range(int(entry["first_seed"]), int(entry["last_seed"]) + 1))
        try:
            read_shard(path, expect_seeds=seeds, expect_config_hash=manifest.get("config_hash"))
        except DatasetError as exc:
            found.damaged[entry["file"]] = str(exc)
            continue
        (found.verified if want is not None else found.unrecorded).append(entry["file"])
    return found


def complete_shards(data_dir: str | Path) -> list[Path]:
    """The shard files the manifest lists as complete, in shard order. A listed shard that is not
    on disk (a partial copy of the dataset, as git holds) is refused, naming the command that
    makes it."""
    manifest = read_manifest(data_dir)
    files = [Path(data_dir) / s["file"] for s in sorted(manifest.get("shards", []), key=lambda s: s["index"])]
    absent = [f.name for f in files if not f.is_file()]
    if absent:
        raise DatasetError(
            f"{data_dir}: {len(absent)} of the {len(files)} shards its manifest lists are not here "
            f"({', '.join(absent[:3])}{', ...' if len(absent) > 3 else ''}); this copy holds part of the "
            f"dataset. Make the rest (the complete shards are skipped): {resume_command(manifest, data_dir)}"
        )
    return files


def load_subtask(data_dir: str | Path, subtask: str, rho_max: float | None = None) -> SubtaskTrajectories:
    """Concatenate one sub-task's trajectories over every complete shard of a dataset.

    rho is recomputed from the stored final and goal orientations with ``rho_max`` (None: the
    labels as collected).
    """
    manifest = read_manifest(data_dir)
    entries = sorted(manifest.get("shards", []), key=lambda e: e["index"])
    if not entries:
        raise DatasetError(f"{data_dir}: the dataset has no complete shard yet")
    # the extracts are read only for shards that are not here (a complete copy never needs the index)
    lacking = [e for e in entries if not (Path(data_dir) / e["file"]).is_file()]
    extracts = usable_extracts(data_dir, manifest) if lacking else {}
    sources: list[tuple[Path, dict[str, Any], bool]] = []
    absent = []
    for e in entries:
        full = Path(data_dir) / e["file"]
        if full.is_file():
            sources.append((full, e, False))
        elif int(e["index"]) in extracts:
            sources.append((extracts[int(e["index"])], e, True))
        else:
            absent.append(e["file"])
    if absent:
        raise DatasetError(
            f"{data_dir}: {len(absent)} of the {len(entries)} shards its manifest lists are not here, in "
            f"full or as a value extract ({', '.join(absent[:3])}{', ...' if len(absent) > 3 else ''}). Make "
            f"them (the complete shards are skipped): {resume_command(manifest, data_dir)}"
        )
    keys = [f"{subtask}/states", f"{subtask}/zeta", *TRIAL_KEYS]
    parts: dict[str, list[np.ndarray]] = {k: [] for k in ("states", "zeta", "rho", "seeds", "dropped", "ok")}
    for f, e, extract in sources:
        if extract:  # the extract of the very shard listed: its seeds and its source's checksum
            seeds = list(range(int(e["first_seed"]), int(e["last_seed"]) + 1))
            sh = read_shard(f, keys=keys, expect_seeds=seeds, kind=(VALUES_FORMAT, VALUES_VERSION))
            if sh.meta.get("source_sha256") != e.get("sha256"):
                raise DatasetError(
                    f"{f}: made from another file than the shard the manifest lists ({e['file']}); "
                    f"remake the extracts where the shards are: avo data-extract {data_dir}"
                )
        else:
            sh = read_shard(f, keys=keys)
        parts["states"].append(sh.arrays[f"{subtask}/states"])
        parts["zeta"].append(sh.arrays[f"{subtask}/zeta"])
        rho = sh.arrays["rho"]
        if rho_max is not None:
            rho = rho_labels(sh.arrays["final_euler"], sh.arrays["goal_euler"], rho_max)
        parts["rho"].append(rho)
        parts["seeds"].append(sh.arrays["seeds"])
        parts["dropped"].append(sh.arrays["dropped"])
        parts["ok"].append(sh.arrays["pregrasp_ok"])
    return SubtaskTrajectories(
        subtask,
        np.concatenate(parts["states"]),
        np.concatenate(parts["zeta"]),
        np.concatenate(parts["rho"]),
        np.concatenate(parts["seeds"]),
        np.concatenate(parts["dropped"]),
        np.concatenate(parts["ok"]),
    )


# ---------------------------------------------------------------------- value extracts
def values_name(index: int) -> str:
    return VALUES_PATTERN.format(int(index))


def read_values_index(data_dir: str | Path) -> dict[int, dict[str, Any]]:
    """The value extracts ``DIR/values/index.json`` lists, by shard index ({} when there is none)."""
    path = Path(data_dir) / VALUES_DIR / VALUES_INDEX
    if not path.is_file():
        return {}
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise DatasetError(
            f"{path}: unreadable index of value extracts ({exc}); remake it: avo data-extract {data_dir}"
        ) from None
    if not isinstance(doc, dict) or (doc.get("format"), doc.get("version")) != (
        VALUES_FORMAT,
        VALUES_VERSION,
    ):
        raise DatasetError(
            f"{path}: not an index of value extracts of this version; remake it: avo data-extract {data_dir}"
        )
    entries = doc.get("shards", [])
    fields = ("index", "file", "sha256", "source_sha256")
    if not isinstance(entries, list) or not all(
        isinstance(e, dict) and all(k in e for k in fields) for e in entries
    ):
        raise DatasetError(
            f"{path}: an entry lacks one of {', '.join(fields)}; remake the index: "
            f"avo data-extract {data_dir}"
        )
    return {int(e["index"]): e for e in entries}


def usable_extracts(
    data_dir: str | Path, manifest: Mapping[str, Any], verify: bool = False
) -> dict[int, Path]:
    """Shard index -> its value extract, for the extracts made from the very shard file the manifest
    lists (the source's SHA-256 is the manifest entry's) and present; ``verify`` also checks each
    extract's own SHA-256 against the index."""
    index = read_values_index(data_dir)
    usable = {}
    for e in manifest.get("shards", []):
        v = index.get(int(e["index"]))
        if v is None or e.get("sha256") is None or v.get("source_sha256") != e["sha256"]:
            continue
        path = Path(data_dir) / VALUES_DIR / v["file"]
        if not path.is_file() or (verify and file_sha256(path) != v.get("sha256")):
            continue
        usable[int(e["index"])] = path
    return usable


@dataclass
class ExtractResult:
    written: list[str]  # extracts made (new, or their shard changed since)
    kept: list[str]  # extracts already up to date
    missing: list[str]  # shards absent here with no usable extract (they cannot be extracted here)
    index: Path


def value_extract_arrays(shard: Shard) -> dict[str, np.ndarray]:
    """What an extract holds of a shard: TRIAL_KEYS as stored, each sub-task's states in float32 and zeta."""
    arrays = {k: shard.arrays[k] for k in TRIAL_KEYS}
    for sub in shard.meta.get("subtasks", []):
        name = sub["name"]
        arrays[f"{name}/states"] = shard.subtask(name, "states").astype(np.float32)
        arrays[f"{name}/zeta"] = shard.subtask(name, "zeta")
    return arrays


def extract_values(data_dir: str | Path, first_shard: int = 0, progress: Any = None) -> ExtractResult:
    """Write the value extract of every listed shard from ``first_shard`` on that is here in full
    (checked against the manifest's SHA-256 first), keep those already made from the same file, and
    write ``DIR/values/index.json``. See the module docstring."""
    manifest = read_manifest(data_dir)
    out = Path(data_dir) / VALUES_DIR
    old = read_values_index(data_dir)
    result = ExtractResult([], [], [], out / VALUES_INDEX)
    entries = {}
    todo = [
        e
        for e in sorted(manifest.get("shards", []), key=lambda e: e["index"])
        if int(e["index"]) >= first_shard
    ]
    for e in todo:
        i, full = int(e["index"]), Path(data_dir) / e["file"]
        name = values_name(i)
        previous = old.get(i)
        if not full.is_file():
            # nothing to extract from: an extract listed before stays listed (a stale one, made from
            # another file than the listed shard, is never read: usable_extracts compares the checksums)
            if previous is not None:
                entries[i] = previous
            if (
                previous is not None
                and previous.get("source_sha256") == e.get("sha256")
                and (out / name).is_file()
                and file_sha256(out / name) == previous.get("sha256")
            ):
                result.kept.append(name)
            else:
                result.missing.append(e["file"])
            if progress:
                progress(1)
            continue
        source_sha = file_sha256(full)
        if e.get("sha256") is not None and source_sha != e["sha256"]:
            raise DatasetError(
                f"{full}: its SHA-256 is not the manifest's, so it is not the shard listed; "
                f"check the dataset with `avo data-check {data_dir}` and remake it before extracting"
            )
        if (
            previous is not None
            and previous.get("source_sha256") == source_sha
            and (out / name).is_file()
            and file_sha256(out / name) == previous.get("sha256")
        ):
            entries[i] = previous
            result.kept.append(name)
        else:
            seeds = list(range(int(e["first_seed"]), int(e["last_seed"]) + 1))
            shard = read_shard(full, expect_seeds=seeds, expect_config_hash=manifest.get("config_hash"))
            out.mkdir(parents=True, exist_ok=True)
            meta = {
                "format": VALUES_FORMAT,
                "version": VALUES_VERSION,
                "index": i,
                "seeds": shard.seeds,
                "config_hash": shard.meta.get("config_hash"),
                "source": e["file"],
                "source_sha256": source_sha,
                "subtasks": [sub["name"] for sub in shard.meta.get("subtasks", [])],
            }
            path = write_shard(out / name, value_extract_arrays(shard), meta)
            entries[i] = {
                "index": i,
                "file": name,
                "sha256": file_sha256(path),
                "source": e["file"],
                "source_sha256": source_sha,
                "trials": int(e["trials"]),
                "first_seed": int(e["first_seed"]),
                "last_seed": int(e["last_seed"]),
            }
            result.written.append(name)
        if progress:
            progress(1)
    # extracts of shards before first_shard stay listed as they were
    for i, v in old.items():
        if i < first_shard:
            entries.setdefault(i, v)
    out.mkdir(parents=True, exist_ok=True)
    doc = {
        "format": VALUES_FORMAT,
        "version": VALUES_VERSION,
        "config_hash": manifest.get("config_hash"),
        "shards": [entries[i] for i in sorted(entries)],
    }
    write_json_atomic(out / VALUES_INDEX, doc)
    return result
