"""``motvla data to-lerobot``: episode shards -> a LeRobot v3.0 dataset."""

from __future__ import annotations

import json
import logging
import math
from pathlib import Path
from typing import Any

import numpy as np

from motvla.core.errors import ConfigError, DataError
from motvla.core.files import replace_dir, write_json_atomic
from motvla.data.lerobot.convert import refuse_overlap
from motvla.data.lerobot.media import INDEX_COLUMNS, encode_png, encode_video, require_extra

log = logging.getLogger("motvla.data.lerobot")


# ---------------------------------------------------------------------- episode shards -> LeRobot v3.0


def export(
    ep_dir: str | Path,
    out: str | Path,
    *,
    fps: float = 20.0,
    video: bool = True,
    vcodec: str = "libsvtav1",
    robot_type: str = "panda",
    progress: bool = True,
) -> Path:
    """Writes the episodes of a shard set as a LeRobot v3.0 dataset: ``observation.state``, ``action``, the frames
    as ``observation.images.base`` (AV1 video as LeRobot records, or with ``video=False`` PNGs in the parquet:
    lossless), the privileged state as ``observation.environment_state``, the canonical prompt as the task, and the
    motion steps as subtasks (``subtask_index``).

    ``out`` is written whole (:func:`replace_dir`): a new or empty directory, or an earlier export (its
    ``meta/info.json`` names what it was exported from), which is replaced, so no file of the earlier export is left
    beside the new ones; any other non-empty directory is refused, and so is an ``out`` equal to, inside or around
    ``ep_dir``."""
    from motvla.data.shards import read_episodes

    pa, pq, _ = require_extra()
    out = Path(out)
    if isinstance(fps, bool) or not isinstance(fps, (int, float)) or not math.isfinite(fps) or fps <= 0:
        raise ConfigError(f"--fps must be the frame rate of the episodes (a number > 0), got {fps}")
    refuse_overlap(Path(ep_dir), out, "episode shard set")
    cam = "observation.images.base"

    def build(out: Path) -> None:
        eps = list(read_episodes(ep_dir))
        if not eps:
            raise DataError(f"{ep_dir} holds no episodes")
        tasks: dict[str, int] = {}
        subtasks: dict[str, int] = {}
        data_cols: dict[str, list] = {
            k: [] for k in ("observation.state", "action", *INDEX_COLUMNS, "subtask_index")
        }
        env_state = all(e.privileged is not None for e in eps)
        if env_state:
            data_cols["observation.environment_state"] = []
        if not video:
            data_cols[cam] = []
        ep_rows, frames_all, index, t_video = [], [], 0, 0.0
        for ei, e in enumerate(eps):
            T = len(e.actions)
            task = e.task_prompts[0]
            ti = tasks.setdefault(task, len(tasks))
            ts = np.arange(T, dtype=np.float32) / fps
            data_cols["observation.state"] += list(e.state.astype(np.float32))
            data_cols["action"] += list(e.actions.astype(np.float32))
            data_cols["timestamp"] += ts.tolist()
            data_cols["frame_index"] += list(range(T))
            data_cols["episode_index"] += [ei] * T
            data_cols["index"] += list(range(index, index + T))
            data_cols["task_index"] += [ti] * T
            data_cols["subtask_index"] += [
                subtasks.setdefault(e.step_texts[int(s)], len(subtasks)) for s in e.step
            ]
            if env_state:
                data_cols["observation.environment_state"] += list(e.privileged.astype(np.float32))
            if video:
                frames_all.append(e.rgb)
            else:
                data_cols[cam] += [{"bytes": encode_png(f), "path": None} for f in e.rgb]
            row = {"episode_index": ei, "tasks": [task], "length": T, "data/chunk_index": 0, "data/file_index": 0,
                   "dataset_from_index": index, "dataset_to_index": index + T,
                   "meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0}  # fmt: skip
            if video:
                row.update({f"videos/{cam}/chunk_index": 0, f"videos/{cam}/file_index": 0,
                            f"videos/{cam}/from_timestamp": t_video, f"videos/{cam}/to_timestamp": t_video + T / fps})  # fmt: skip
                t_video += T / fps
            ep_rows.append(row)
            index += T
        H, W = eps[0].rgb.shape[1:3]
        arrays = {}
        for k, v in data_cols.items():
            if k in ("observation.state", "action", "observation.environment_state"):
                a = np.stack(v).astype(np.float32)
                arrays[k] = pa.FixedSizeListArray.from_arrays(pa.array(a.reshape(-1)), a.shape[1])
            elif k == cam:
                arrays[k] = pa.array(v, pa.struct([("bytes", pa.binary()), ("path", pa.string())]))
            elif k == "timestamp":
                arrays[k] = pa.array(v, pa.float32())
            else:
                arrays[k] = pa.array(v, pa.int64())
        (out / "data" / "chunk-000").mkdir(parents=True, exist_ok=True)
        pq.write_table(
            pa.table(arrays), out / "data" / "chunk-000" / "file-000.parquet", compression="snappy"
        )
        (out / "meta" / "episodes" / "chunk-000").mkdir(parents=True, exist_ok=True)
        pq.write_table(
            pa.Table.from_pylist(ep_rows), out / "meta" / "episodes" / "chunk-000" / "file-000.parquet"
        )
        _write_indexed(out / "meta" / "tasks.parquet", tasks, "task")
        _write_indexed(out / "meta" / "subtasks.parquet", subtasks, "subtask")
        if video:
            encode_video(
                np.concatenate(frames_all), out / "videos" / cam / "chunk-000" / "file-000.mp4", fps, vcodec
            )

        def vec(d: int) -> dict[str, Any]:
            return {"dtype": "float32", "shape": [d], "names": None}

        features = {
            "observation.state": vec(eps[0].state.shape[1]),
            "action": vec(eps[0].actions.shape[1]),
            cam: {"dtype": "video" if video else "image", "shape": [H, W, 3], "names": ["height", "width", "channels"],
                  **({"info": {"video.height": H, "video.width": W, "video.codec": "av1" if "av1" in vcodec else vcodec,
                               "video.pix_fmt": "yuv420p", "video.is_depth_map": False, "video.fps": fps,
                               "video.channels": 3, "has_audio": False}} if video else {})},
            **({"observation.environment_state": vec(eps[0].privileged.shape[1])} if env_state else {}),
            "timestamp": {"dtype": "float32", "shape": [1], "names": None},
            "frame_index": {"dtype": "int64", "shape": [1], "names": None},
            "episode_index": {"dtype": "int64", "shape": [1], "names": None},
            "index": {"dtype": "int64", "shape": [1], "names": None},
            "task_index": {"dtype": "int64", "shape": [1], "names": None},
            "subtask_index": {"dtype": "int64", "shape": [1], "names": None},
        }  # fmt: skip
        info = {"codebase_version": "v3.0", "robot_type": robot_type, "total_episodes": len(eps),
                "total_frames": index, "total_tasks": len(tasks), "chunks_size": 1000, "data_files_size_in_mb": 100,
                "video_files_size_in_mb": 200, "fps": fps, "splits": {"train": f"0:{len(eps)}"},
                "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
                "video_path": "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4" if video else None,
                "features": features, "motvla": {"exported_from": str(Path(ep_dir).resolve())}}  # fmt: skip
        stats = {}
        for k in ("observation.state", "action", *(["observation.environment_state"] if env_state else [])):
            a = np.stack(data_cols[k])
            stats[k] = {"min": a.min(0).tolist(), "max": a.max(0).tolist(), "mean": a.mean(0).tolist(),
                        "std": a.std(0).tolist(), "count": [len(a)]}  # fmt: skip
        write_json_atomic(out / "meta" / "stats.json", stats, indent=2)
        write_json_atomic(
            out / "meta" / "info.json", info, indent=2
        )  # last: its presence says the export finished

    replace_dir(out, build, "motvla data to-lerobot", _was_exported, ("meta", "data", "videos"))
    return out


def _was_exported(out: Path) -> bool:
    """An earlier ``motvla data to-lerobot`` output: its info.json names the shard set it was exported from."""
    try:
        info = json.loads((out / "meta" / "info.json").read_text())
        return "exported_from" in info.get("motvla", {})
    except (OSError, ValueError, AttributeError, TypeError):
        return False


def _write_indexed(path: Path, names: dict[str, int], what: str) -> None:
    """``meta/tasks.parquet`` as LeRobot writes it with pandas: the text is the (pandas) index, ``<what>_index`` the
    column, so that ``pandas.read_parquet`` gives LeRobot the frame it expects."""
    pa, pq, _ = require_extra()
    texts = list(names)
    table = pa.table(
        {f"{what}_index": pa.array([names[t] for t in texts], pa.int64()), what: pa.array(texts)}
    )
    meta = {"index_columns": [what], "column_indexes": [],
            "columns": [{"name": f"{what}_index", "field_name": f"{what}_index", "pandas_type": "int64",
                         "numpy_type": "int64", "metadata": None},
                        {"name": what, "field_name": what, "pandas_type": "unicode", "numpy_type": "object",
                         "metadata": None}], "creator": {"library": "pyarrow", "version": pa.__version__},
            "pandas_version": "2.2.3"}  # fmt: skip
    pq.write_table(table.replace_schema_metadata({b"pandas": json.dumps(meta).encode()}), path)
