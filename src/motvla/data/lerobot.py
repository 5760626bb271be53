"""LeRobot datasets in and out, read and written with pyarrow and PyAV (the ``lerobot`` extra): ``motvla data lerobot``
converts a local LeRobot dataset into episode shards (stage 2) and, where it carries language annotations per frame
(v3.0's ``subtask_index``), robot VQA shards (stage 1); ``motvla data to-lerobot`` writes the demos made here in
LeRobot's v3.0 layout.

The ``lerobot`` package itself is not a dependency: its pins (torch < 2.11, diffusers < 0.36, wandb < 0.25) disagree
with ours. The format is LeRobot's, as its ``lerobot/datasets/utils.py`` lays it out:

v3.0 (LeRobot >= 0.4)::

    meta/info.json                                   codebase_version, fps, features, data_path, video_path
    meta/tasks.parquet                               task (the index) -> task_index
    meta/subtasks.parquet                            subtask -> subtask_index (optional: per-frame language)
    meta/episodes/chunk-000/file-000.parquet         episode_index, tasks, length, data/{chunk,file}_index,
                                                     dataset_{from,to}_index, videos/<key>/{chunk,file}_index,
                                                     videos/<key>/{from,to}_timestamp
    meta/stats.json
    data/chunk-000/file-000.parquet                  one row per frame: features + timestamp, frame_index,
                                                     episode_index, index, task_index
    videos/<key>/chunk-000/file-000.mp4              episodes back to back (AV1 by default)

v2.1 (read only): ``meta/episodes.jsonl``, ``meta/tasks.jsonl``, one parquet and one mp4 per episode
(``data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet``).

An image feature (``dtype: image``) is a parquet struct of PNG bytes; a video feature is decoded with PyAV (dav1d for
AV1) and each frame matched to its row's ``timestamp``.
"""

from __future__ import annotations

import io
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

SUPPORTED_VERSIONS = ("v2.1", "v3.0")
INDEX_COLUMNS = ("timestamp", "frame_index", "episode_index", "index", "task_index")


def _require():
    try:
        import av
        import pyarrow
        import pyarrow.parquet
    except ImportError as e:
        raise ImportError(
            f"LeRobot datasets need the lerobot extra: pip install -e '.[lerobot]' ({e})"
        ) from e
    return pyarrow, pyarrow.parquet, av


# ---------------------------------------------------------------------- reading


@dataclass
class LeRobotEpisode:
    index: int
    tasks: list[str]
    columns: dict[str, np.ndarray]
    """Per-frame columns (T, ...) of the data parquet (lists as 2-D arrays)."""
    images: dict[str, np.ndarray]
    """Per camera key, (T, H, W, 3) uint8."""


class LeRobotDataset:
    """A local LeRobot dataset directory (v2.1 or v3.0), read without the lerobot package."""

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)
        info_path = self.root / "meta" / "info.json"
        if not info_path.is_file():
            raise FileNotFoundError(
                f"{self.root} is not a LeRobot dataset: it has no meta/info.json (pass the dataset's root directory, "
                "the one with meta/, data/ and videos/)"
            )
        self.info = json.loads(info_path.read_text())
        self.version = str(self.info.get("codebase_version"))
        if self.version not in SUPPORTED_VERSIONS:
            raise ValueError(
                f"{self.root} is a LeRobot {self.version} dataset; this reader knows {SUPPORTED_VERSIONS} (convert it "
                "with LeRobot's own converter first)"
            )
        self.fps = float(self.info["fps"])
        self.features: dict[str, dict[str, Any]] = self.info["features"]
        self.cameras = [k for k, f in self.features.items() if f.get("dtype") in ("video", "image")]
        self.tasks = self._read_named("tasks", "task")
        sub = self.root / "meta" / "subtasks.parquet"
        self.subtasks = self._read_named("subtasks", "subtask") if sub.is_file() else None
        self.episodes = self._read_episodes()

    def _read_named(self, what: str, name: str) -> dict[int, str]:
        """index -> text of meta/<what>.parquet (v3.0: the text is the pandas index) or meta/<what>.jsonl (v2.1)."""
        _, pq, _ = _require()
        jsonl = self.root / "meta" / f"{what}.jsonl"
        if self.version == "v2.1" and jsonl.is_file():
            rows = [json.loads(line) for line in jsonl.read_text().splitlines() if line.strip()]
            return {int(r[f"{name}_index"]): r[name] for r in rows}
        t = pq.read_table(self.root / "meta" / f"{what}.parquet")
        idx = t.column(f"{name}_index").to_pylist()
        text_cols = [c for c in t.column_names if c != f"{name}_index"]
        if len(text_cols) != 1:
            raise ValueError(
                f"meta/{what}.parquet has columns {t.column_names}; expected {name}_index and the text"
            )
        return dict(zip((int(i) for i in idx), t.column(text_cols[0]).to_pylist(), strict=True))

    def _read_episodes(self) -> list[dict[str, Any]]:
        _, pq, _ = _require()
        if self.version == "v2.1":
            path = self.root / "meta" / "episodes.jsonl"
            return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
        rows: list[dict[str, Any]] = []
        for f in sorted((self.root / "meta" / "episodes").glob("chunk-*/file-*.parquet")):
            t = pq.read_table(f, columns=[c for c in pq.read_schema(f).names if not c.startswith("stats/")])
            rows.extend(t.to_pylist())
        if not rows:
            raise ValueError(f"{self.root}/meta/episodes holds no episode metadata")
        return sorted(rows, key=lambda r: r["episode_index"])

    def __len__(self) -> int:
        return len(self.episodes)

    def _data_path(self, ep: dict[str, Any]) -> Path:
        if self.version == "v2.1":
            chunk = ep["episode_index"] // int(self.info.get("chunks_size", 1000))
            rel = self.info["data_path"].format(episode_chunk=chunk, episode_index=ep["episode_index"])
        else:
            rel = self.info["data_path"].format(
                chunk_index=ep["data/chunk_index"], file_index=ep["data/file_index"]
            )
        return self.root / rel

    def _video_path(self, ep: dict[str, Any], key: str) -> Path:
        if self.version == "v2.1":
            chunk = ep["episode_index"] // int(self.info.get("chunks_size", 1000))
            rel = self.info["video_path"].format(
                episode_chunk=chunk, video_key=key, episode_index=ep["episode_index"]
            )
        else:
            rel = self.info["video_path"].format(video_key=key, chunk_index=ep[f"videos/{key}/chunk_index"],
                                                 file_index=ep[f"videos/{key}/file_index"])  # fmt: skip
        return self.root / rel

    def episode(self, i: int, cameras: list[str] | None = None) -> LeRobotEpisode:
        """Episode ``i`` (position in :attr:`episodes`): its columns and the frames of ``cameras`` (default all)."""
        pa, pq, _ = _require()
        ep = self.episodes[i]
        path = self._data_path(ep)
        if not path.is_file():
            raise FileNotFoundError(f"episode {ep['episode_index']}'s data file {path} is missing")
        table = pq.read_table(path)
        if self.version == "v3.0":  # a file holds several episodes: this one's rows
            import pyarrow.compute as pc

            table = table.filter(pc.equal(table.column("episode_index"), ep["episode_index"]))
        n = table.num_rows
        if n != int(ep["length"]):
            raise ValueError(
                f"episode {ep['episode_index']} has {n} rows in {path}, its metadata says {ep['length']}"
            )
        order = np.argsort(table.column("frame_index").to_numpy())
        columns: dict[str, np.ndarray] = {}
        images: dict[str, np.ndarray] = {}
        for name in table.column_names:
            col = table.column(name).combine_chunks()
            if self.features.get(name, {}).get("dtype") == "image":
                images[name] = _decode_pngs(col)[order]
            elif pa.types.is_list(col.type) or pa.types.is_fixed_size_list(col.type):
                columns[name] = col.flatten().to_numpy(zero_copy_only=False).reshape(n, -1)[order]
            else:
                columns[name] = col.to_numpy(zero_copy_only=False)[order]
        for key in cameras if cameras is not None else self.cameras:
            if key in images:
                continue
            if self.features.get(key, {}).get("dtype") != "video":
                raise ValueError(f"{key!r} is not a camera of this dataset; its cameras: {self.cameras}")
            start = float(ep.get(f"videos/{key}/from_timestamp", 0.0))
            images[key] = decode_video(self._video_path(ep, key), start + columns["timestamp"], self.fps)
        tasks = ep.get("tasks") or [self.tasks[int(t)] for t in np.unique(columns.get("task_index", []))]
        return LeRobotEpisode(int(ep["episode_index"]), list(tasks), columns, images)


def _decode_pngs(col) -> np.ndarray:
    from PIL import Image

    out = []
    for item in col.to_pylist():
        data = item["bytes"] if isinstance(item, dict) else item
        with Image.open(io.BytesIO(data)) as im:
            out.append(np.asarray(im.convert("RGB")))
    return np.stack(out)


def decode_video(path: Path, times: np.ndarray, fps: float) -> np.ndarray:
    """The frames of ``path`` at ``times`` (seconds), (T, H, W, 3) uint8: each the decoded frame nearest its time,
    refused if none is within half a frame period."""
    _, _, av = _require()
    if not Path(path).is_file():
        raise FileNotFoundError(f"the video {path} is missing")
    half = 0.5 / fps
    lo, hi = float(times.min()) - half, float(times.max()) + half
    got_t, got_f = [], []
    with av.open(str(path)) as container:
        stream = container.streams.video[0]
        if lo > 1.0:  # seek to the keyframe before the episode (a file holds several)
            container.seek(int(max(lo - 1.0, 0) / stream.time_base), stream=stream, backward=True)
        for frame in container.decode(stream):
            t = float(frame.pts * stream.time_base)
            if t > hi:
                break
            if t >= lo:
                got_t.append(t)
                got_f.append(frame.to_ndarray(format="rgb24"))
    if not got_t:
        raise ValueError(f"{path} has no frames between {lo:.3f} s and {hi:.3f} s")
    got = np.asarray(got_t)
    pick = np.abs(got[None, :] - np.asarray(times)[:, None]).argmin(1)
    worst = float(np.abs(got[pick] - times).max())
    if worst > half + 1e-6:
        raise ValueError(
            f"{path}: a frame of the episode is {worst:.3f} s from any decoded frame (fps {fps})"
        )
    return np.stack([got_f[i] for i in pick])


# ---------------------------------------------------------------------- LeRobot -> episode shards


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
    frame). Returns a summary."""
    from motvla.data.formats import EPISODE_FORMAT, Episode
    from motvla.data.shards import write_shards
    from motvla.data.stats import compute_episode_stats

    ds = LeRobotDataset(repo_dir)
    out = Path(out)
    cam = camera or (ds.cameras[0] if ds.cameras else None)
    if cam is None:
        raise ValueError(
            f"{repo_dir} has no camera feature (features: {sorted(ds.features)}); motvla needs frames"
        )
    if cam not in ds.cameras:
        raise ValueError(f"--camera {cam!r} is not one of the dataset's cameras {ds.cameras}")
    for k in (state_key, action_key, env_state_key):
        if k is not None and k not in ds.features:
            raise ValueError(f"{k!r} is not a feature of {repo_dir}; its features: {sorted(ds.features)}")
    n = len(ds)
    n_val = val_episodes if val_episodes is not None else max(1, round(0.1 * n)) if n > 1 else 0
    if not 0 <= n_val < n:
        raise ValueError(f"--val_episodes {n_val} leaves no training episodes of {n}")
    name = ds.root.name
    steps = ds.subtasks is not None and "subtask_index" in ds.features

    def make(i: int):
        e = ds.episode(i, [cam])
        rgb = e.images[cam]
        if image_size is not None and rgb.shape[1:3] != (image_size, image_size):
            from motvla.model.vision import resize_image

            rgb = np.stack([resize_image(f, image_size) for f in rgb])
        if steps:
            sub = e.columns["subtask_index"].astype(np.int64)
            texts = [ds.subtasks[k] for k in sorted(ds.subtasks)]
            step = np.asarray([sorted(ds.subtasks).index(int(s)) for s in sub], np.int64)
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
              "image_size": image_size}  # fmt: skip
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
        from motvla.sim.dataset import write_robot_vqa

        for split in ("train", "val"):
            if (out / "episodes" / split / "manifest.json").is_file():
                write_robot_vqa(
                    out / "episodes" / split, out / "vqa" / split, vqa_stride, [0], progress, stats
                )
        summary["vqa"] = True
    return summary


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
    motion steps as subtasks (``subtask_index``)."""
    from motvla.data.shards import read_episodes
    from motvla.locks import OutputLock, write_json_atomic

    pa, pq, _ = _require()
    out = Path(out)
    cam = "observation.images.base"
    with OutputLock(out, what="motvla data to-lerobot"):
        eps = list(read_episodes(ep_dir))
        if not eps:
            raise ValueError(f"{ep_dir} holds no episodes")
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
                data_cols[cam] += [{"bytes": _png(f), "path": None} for f in e.rgb]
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
    return out


def _png(frame: np.ndarray) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(frame).save(buf, format="PNG")
    return buf.getvalue()


def _write_indexed(path: Path, names: dict[str, int], what: str) -> None:
    """``meta/tasks.parquet`` as LeRobot writes it with pandas: the text is the (pandas) index, ``<what>_index`` the
    column, so that ``pandas.read_parquet`` gives LeRobot the frame it expects."""
    pa, pq, _ = _require()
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


def encode_video(frames: np.ndarray, path: Path, fps: float, vcodec: str = "libsvtav1") -> None:
    """(N, H, W, 3) uint8 frames -> an mp4 as LeRobot encodes them (AV1, yuv420p, a keyframe every 2 frames)."""
    import os
    from fractions import Fraction

    _, _, av = _require()
    os.environ.setdefault("SVT_LOG", "1")  # SVT-AV1's banner and info lines off; its errors still show
    path.parent.mkdir(parents=True, exist_ok=True)
    H, W = frames.shape[1:3]
    if H % 2 or W % 2:
        raise ValueError(f"yuv420p video needs even frame sides, got {W}x{H}")
    with av.open(str(path), "w") as container:
        stream = container.add_stream(vcodec, rate=Fraction(fps).limit_denominator(1000),
                                      options={"g": "2", "crf": "30"} if "av1" in vcodec else {"g": "2"})  # fmt: skip
        stream.width, stream.height, stream.pix_fmt = W, H, "yuv420p"
        for f in frames:
            for packet in stream.encode(av.VideoFrame.from_ndarray(f, format="rgb24")):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)
