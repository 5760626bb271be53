"""``motvla data lerobot``: a LeRobot dataset -> episode shards (stage 2) and robot VQA shards (stage 1)."""

from __future__ import annotations

import hashlib
import json
import logging
import os
from pathlib import Path
from typing import Any

import numpy as np

from motvla.core.errors import ConfigError
from motvla.core.files import replace_dir, write_json_atomic
from motvla.data.lerobot.media import SOURCE_STAMP, LeRobotDatasetError
from motvla.data.lerobot.reading import LeRobotDataset

log = logging.getLogger("motvla.data.lerobot")


# ---------------------------------------------------------------------- output directories


def refuse_overlap(src: Path, out: Path, src_name: str) -> None:
    """``--out`` equal to, inside or around the input: replacing it would delete or mix the input."""
    s, o = src.resolve(), out.resolve()
    if o == s or o.is_relative_to(s) or s.is_relative_to(o):
        rel = "is" if o == s else "is inside" if o.is_relative_to(s) else "contains"
        raise ConfigError(
            f"--out {out} {rel} the input {src_name} {src}; writing there would replace or mix into the "
            "input: pass an --out outside it"
        )


# ---------------------------------------------------------------------- LeRobot -> episode shards


def source_stamp(root: str | Path) -> dict[str, list]:
    """What a conversion was made from: per file of the dataset (hidden ones skipped), its size and modification
    time, and for ``meta/`` (small: info.json, tasks, episode metadata, stats) the SHA-256 of its bytes.

    An in-place edit rewrites a file, which changes its modification time (and mostly its size), so size + mtime
    catch it without reading the data and videos (gigabytes, minutes to hash on every rerun); ``meta/`` is hashed as
    well, so an edit there is caught even by a tool that keeps the mtime. A copy of the dataset (new mtimes) is taken
    for a change: a rebuild too many, never one too few.
    """
    root = Path(root)
    files: dict[str, list] = {}
    for dirpath, dirnames, filenames in os.walk(root):
        dirnames[:] = sorted(d for d in dirnames if not d.startswith("."))
        for name in sorted(filenames):
            if name.startswith("."):
                continue
            p = Path(dirpath) / name
            st = p.stat()
            rel = p.relative_to(root).as_posix()
            entry: list = [st.st_size, st.st_mtime_ns]
            if rel.startswith("meta/"):
                entry.append(hashlib.sha256(p.read_bytes()).hexdigest())
            files[rel] = entry
    return files


def _stamp_digest(files: dict[str, list]) -> str:
    return hashlib.sha256(json.dumps(files, sort_keys=True).encode()).hexdigest()


def _read_stamp(out: Path) -> dict[str, Any] | None:
    try:
        rec = json.loads((out / SOURCE_STAMP).read_text())
    except (OSError, ValueError):
        return None
    return rec if isinstance(rec, dict) else None


def _was_converted(out: Path) -> bool:
    """An earlier ``motvla data lerobot`` output: its stamp, or (written before stamps) a LeRobot episode set."""
    if _read_stamp(out) is not None:
        return True
    try:
        return (
            json.loads((out / "episodes" / "train" / "manifest.json").read_text()).get("source") == "lerobot"
        )
    except (OSError, ValueError, AttributeError):
        return False


def convert(
    repo_dir: str | Path,
    out: str | Path,
    *,
    camera: str | None = None,
    state_key: str = "observation.state",
    action_key: str = "action",
    env_state_key: str | None = None,
    image_size: int | None = None,
    val_episodes: int | None = None,
    vqa_stride: int = 2,
    progress: bool = True,
) -> dict[str, Any]:
    """Episode shards ``<out>/episodes/{train,val}`` (with their statistics) from a LeRobot dataset, and robot VQA
    shards ``<out>/vqa/{train,val}`` where its frames carry language (``subtask_index``: the motion step of each
    frame). Returns a summary; its ``output`` says what happened to ``out``.

    ``out`` is written whole (:func:`replace_dir`): a new or empty directory, or an earlier output of this command,
    which is replaced; any other non-empty directory is refused. ``<out>/lerobot_source.json`` records the
    dataset's :func:`source_stamp` and the settings: a rerun with both unchanged keeps ``out`` as it is (nothing is
    rewritten); after an in-place edit of the dataset, or with other settings, ``out`` is rebuilt.
    """
    if isinstance(vqa_stride, bool) or not isinstance(vqa_stride, int) or vqa_stride < 1:
        raise ConfigError(
            f"--vqa_stride must be an integer >= 1 (one robot VQA sample every N frames), got {vqa_stride}"
        )
    if image_size is not None and image_size < 1:
        raise ConfigError(
            f"--image_size must be >= 1 (or left out to keep the frames' size), got {image_size}"
        )
    if val_episodes is not None and val_episodes < 0:
        raise ConfigError(f"--val_episodes must be >= 0, got {val_episodes}")
    ds = LeRobotDataset(repo_dir)
    out = Path(out)
    refuse_overlap(ds.root, out, "dataset")
    cam = camera or (ds.cameras[0] if ds.cameras else None)
    if cam is None:
        raise LeRobotDatasetError(
            f"{repo_dir} has no camera feature (features: {sorted(ds.features)}); motvla needs frames"
        )
    if cam not in ds.cameras:
        raise ConfigError(f"--camera {cam!r} is not one of the dataset's cameras {ds.cameras}")
    for k in (state_key, action_key, env_state_key):
        if k is not None and k not in ds.features:
            raise ConfigError(f"{k!r} is not a feature of {repo_dir}; its features: {sorted(ds.features)}")
    n = len(ds)
    n_val = val_episodes if val_episodes is not None else max(1, round(0.1 * n)) if n > 1 else 0
    if not 0 <= n_val < n:
        raise ConfigError(f"--val_episodes {n_val} leaves no training episodes of {n}")
    settings = {"camera": cam, "state_key": state_key, "action_key": action_key, "env_state_key": env_state_key,
                "image_size": image_size, "val_episodes": n_val, "vqa_stride": vqa_stride}  # fmt: skip
    files = source_stamp(ds.root)
    stamp = _stamp_digest(files)
    before = _read_stamp(out)
    if before is not None and before.get("stamp") == stamp and before.get("settings") == settings:
        summary = dict(before.get("summary") or {})
        summary["output"] = (
            f"up to date: {ds.root} and the settings are unchanged since {out} was made; kept as is"
        )
        return summary
    if before is None:
        why = ""
    elif before.get("settings") != settings:
        why = " (other settings)"
    else:
        old = before.get("files") or {}
        changed = sorted(k for k in old.keys() | files.keys() if old.get(k) != files.get(k))
        why = f" (the dataset changed since: {', '.join(changed[:5])}{' ...' if len(changed) > 5 else ''})"

    def build(tmp: Path) -> dict[str, Any]:
        summary = _convert_into(ds, tmp, cam, state_key, action_key, env_state_key, image_size, n_val, vqa_stride,
                                progress, stamp)  # fmt: skip
        for split in ("train", "val"):  # the VQA manifests name their episodes where they will be
            m = tmp / "vqa" / split / "manifest.json"
            if m.is_file():
                rec = json.loads(m.read_text())
                rec["episodes"] = str(out / "episodes" / split)
                write_json_atomic(m, rec, indent=2)
        write_json_atomic(tmp / SOURCE_STAMP, {"lerobot_dir": str(ds.root.resolve()), "stamp": stamp,
                                               "settings": settings, "summary": summary, "files": files})  # fmt: skip
        return summary

    summary, note = replace_dir(
        out, build, "motvla data lerobot", _was_converted, ("episodes", "vqa", SOURCE_STAMP)
    )
    summary["output"] = f"{note}{why}: {out}"
    return summary


def _convert_into(ds: LeRobotDataset, out: Path, cam: str, state_key: str, action_key: str,
                  env_state_key: str | None, image_size: int | None, n_val: int, vqa_stride: int, progress: bool,
                  stamp: str) -> dict[str, Any]:  # fmt: skip
    from motvla.data.formats import EPISODE_FORMAT, Episode
    from motvla.data.shards import write_shards
    from motvla.data.stats import compute_episode_stats

    n = len(ds)
    name = ds.root.name
    steps = ds.subtasks is not None and "subtask_index" in ds.features
    need = tuple(k for k in (state_key, action_key, env_state_key, "subtask_index" if steps else None) if k)

    def make(i: int):
        e = ds.episode(i, [cam], require=need)
        rgb = e.images[cam]
        if image_size is not None and rgb.shape[1:3] != (image_size, image_size):
            from motvla.model.vision import resize_image

            rgb = np.stack([resize_image(f, image_size) for f in rgb])
        if steps:
            sub = e.columns["subtask_index"].astype(np.int64)
            known = sorted(ds.subtasks)
            unknown = sorted(set(sub.tolist()) - set(known))
            if unknown:
                raise LeRobotDatasetError(
                    f"episode {e.index}: subtask_index {unknown[:5]} not in meta/subtasks.parquet ({known[:10]}); "
                    "the dataset is inconsistent: re-download it"
                )
            texts = [ds.subtasks[k] for k in known]
            step = np.searchsorted(known, sub).astype(np.int64)
        else:  # no per-frame language: the whole episode is one step, its task
            texts, step = [e.tasks[0]], np.zeros(len(rgb), np.int64)
        return Episode(
            key=f"{name}-ep{e.index:06d}",
            rgb=np.ascontiguousarray(rgb, np.uint8),
            state=e.columns[state_key].astype(np.float32),
            actions=e.columns[action_key].astype(np.float32),
            step=step,
            step_texts=texts,
            task_prompts=list(e.tasks),
            env_id=f"lerobot/{name}",
            control_mode=str(ds.info.get("robot_type") or "lerobot"),
            seed=e.index,
            success=True,
            privileged=None if env_state_key is None else e.columns[env_state_key].astype(np.float32),
        )

    record = {"source": "lerobot", "lerobot_dir": str(ds.root.resolve()), "codebase_version": ds.version,
              "fps": ds.fps, "camera": cam, "state_key": state_key, "action_key": action_key,
              "image_size": image_size, "source_stamp": stamp}  # fmt: skip
    summary: dict[str, Any] = {"episodes": n, "codebase_version": ds.version, "camera": cam}
    for split, idx in (("train", range(n_val, n)), ("val", range(n_val))):
        if not len(idx):
            continue
        picks = list(idx)
        m = write_shards(out / "episodes" / split, lambda j, picks=picks: make(picks[j]), len(picks),
                         fmt=EPISODE_FORMAT, prefix="lerobot", samples_per_shard=8,
                         extra={**record, "split": split, "episode_indices": [ds.episodes[j]["episode_index"] for j in picks]},
                         desc=f"LeRobot {name} ({split})", progress=progress)  # fmt: skip
        summary[split] = m["num_samples"]
    stats = compute_episode_stats(out / "episodes" / "train", progress=False)["state"]
    if steps:
        from motvla.data.robot_vqa import write_robot_vqa

        for split in ("train", "val"):
            if (out / "episodes" / split / "manifest.json").is_file():
                write_robot_vqa(
                    out / "episodes" / split, out / "vqa" / split, vqa_stride, [0], progress, stats
                )
        summary["vqa"] = True
    return summary
