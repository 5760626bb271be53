"""Reading a local LeRobot dataset (v2.1, v3.0), checked as it is read (see :mod:`motvla.data.lerobot`)."""

from __future__ import annotations

import json
import logging
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from motvla.core.errors import ConfigError, MissingPathError
from motvla.data.lerobot.media import (
    PATH_FIELDS,
    SUPPORTED_VERSIONS,
    LeRobotDatasetError,
    check_frame_indices,
    check_timestamps,
    decode_pngs,
    decode_video,
    int_field,
    need,
    read_jsonl,
    require_extra,
)
from motvla.data.lerobot.templates import fill_path_template, path_inside

log = logging.getLogger("motvla.data.lerobot")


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
    """A local LeRobot dataset directory (v2.1 or v3.0), read without the lerobot package.

    ``meta/`` is read and checked here; an episode's rows and frames when :meth:`episode` reads them.
    """

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)
        info_path = self.root / "meta" / "info.json"
        if not info_path.is_file():
            raise MissingPathError(
                f"{self.root} is not a LeRobot dataset: it has no meta/info.json (pass the dataset's root directory, "
                "the one with meta/, data/ and videos/)"
            )
        try:
            self.info = json.loads(info_path.read_text())
        except ValueError as e:
            raise LeRobotDatasetError(f"{info_path} is not valid JSON ({e}); re-download the dataset") from e
        if not isinstance(self.info, dict):
            raise LeRobotDatasetError(f"{info_path} holds a {type(self.info).__name__}, not an object")
        where = str(info_path)
        self.version = str(need(self.info, "codebase_version", where))
        if self.version not in SUPPORTED_VERSIONS:
            raise LeRobotDatasetError(
                f"{self.root} is a LeRobot {self.version} dataset; this reader knows {SUPPORTED_VERSIONS} (convert it "
                "with LeRobot's own converter first)"
            )
        fps = need(self.info, "fps", where)
        if isinstance(fps, bool) or not isinstance(fps, (int, float)) or not math.isfinite(fps) or fps <= 0:
            raise LeRobotDatasetError(
                f"{where}: fps is {fps!r}; it must be the frame rate the dataset was recorded at (a number > 0), "
                "as LeRobot writes it: fix meta/info.json"
            )
        self.fps = float(fps)
        self.features: dict[str, dict[str, Any]] = need(self.info, "features", where)
        if not isinstance(self.features, dict) or not all(
            isinstance(f, dict) for f in self.features.values()
        ):
            raise LeRobotDatasetError(f"{where}: features must map each feature's name to its description")
        self.cameras = [k for k, f in self.features.items() if f.get("dtype") in ("video", "image")]
        self.chunks_size = 1000
        if self.version == "v2.1":
            self.chunks_size = int_field(self.info.get("chunks_size", 1000), "chunks_size", where, minimum=1)
        # The templates are checked now, with stand-in values: a bad one is named before anything is converted.
        self._path("data_path", {k: 0 for k in PATH_FIELDS[self.version]["data_path"]})
        for key in self.cameras:
            if self.features[key].get("dtype") == "video":
                self._path("video_path", {**dict.fromkeys(PATH_FIELDS[self.version]["video_path"], 0),
                                          "video_key": key})  # fmt: skip
        self.tasks = self._read_named("tasks", "task")
        sub = self.root / "meta" / "subtasks.parquet"
        self.subtasks = self._read_named("subtasks", "subtask") if sub.is_file() else None
        self.episodes = self._read_episodes()

    def _read_named(self, what: str, name: str) -> dict[int, str]:
        """index -> text of meta/<what>.parquet (v3.0: the text is the pandas index) or meta/<what>.jsonl (v2.1)."""
        pa, pq, _ = require_extra()
        jsonl = self.root / "meta" / f"{what}.jsonl"
        if self.version == "v2.1" and jsonl.is_file():
            out = {}
            for r, where in read_jsonl(jsonl):
                out[int_field(need(r, f"{name}_index", where), f"{name}_index", where)] = need(r, name, where)
            return out
        path = self.root / "meta" / f"{what}.parquet"
        if not path.is_file():
            alt = f" or meta/{what}.jsonl" if self.version == "v2.1" else ""
            raise MissingPathError(
                f"{self.root} has no meta/{what}.parquet{alt}: the dataset is incomplete (re-download it)"
            )
        try:
            t = pq.read_table(path)
        except pa.ArrowException as e:
            raise LeRobotDatasetError(
                f"{path} cannot be read as parquet ({e}); re-download the dataset"
            ) from e
        if f"{name}_index" not in t.column_names:
            raise LeRobotDatasetError(f"{path} has no column {name}_index (columns: {t.column_names})")
        idx = t.column(f"{name}_index").to_pylist()
        text_cols = [c for c in t.column_names if c != f"{name}_index"]
        if len(text_cols) != 1:
            raise LeRobotDatasetError(
                f"meta/{what}.parquet has columns {t.column_names}; expected {name}_index and the text"
            )
        return dict(zip((int(i) for i in idx), t.column(text_cols[0]).to_pylist(), strict=True))

    def _read_episodes(self) -> list[dict[str, Any]]:
        pa, pq, _ = require_extra()
        rows: list[tuple[dict[str, Any], str]] = []
        if self.version == "v2.1":
            path = self.root / "meta" / "episodes.jsonl"
            if not path.is_file():
                raise MissingPathError(
                    f"{self.root} has no meta/episodes.jsonl: the dataset is incomplete (re-download it)"
                )
            rows = list(read_jsonl(path))
        else:
            for f in sorted((self.root / "meta" / "episodes").glob("chunk-*/file-*.parquet")):
                try:
                    names = pq.read_schema(f).names
                    t = pq.read_table(f, columns=[c for c in names if not c.startswith("stats/")])
                except pa.ArrowException as e:
                    raise LeRobotDatasetError(f"{f} cannot be read as parquet ({e}); re-download it") from e
                rows.extend((r, f"{f} row {i}") for i, r in enumerate(t.to_pylist()))
        if not rows:
            raise LeRobotDatasetError(f"{self.root}/meta/episodes holds no episode metadata")
        seen: dict[int, str] = {}
        self._where: dict[int, str] = {}
        for r, where in rows:
            e = int_field(need(r, "episode_index", where), "episode_index", where)
            int_field(need(r, "length", where), "length", where, minimum=1)
            if e in seen:
                raise LeRobotDatasetError(f"{where}: episode {e} is listed twice (first at {seen[e]})")
            seen[e] = where
            self._where[e] = where
        return sorted((r for r, _ in rows), key=lambda r: r["episode_index"])

    def __len__(self) -> int:
        return len(self.episodes)

    def _path(self, key: str, values: dict[str, Any]) -> Path:
        where = f"{self.root / 'meta' / 'info.json'} {key}"
        template = self.info.get(key)
        if not isinstance(template, str) or not template:
            raise LeRobotDatasetError(
                f"{where} is {template!r}; it must be the path template of the "
                f"{'data files' if key == 'data_path' else 'videos'} (LeRobot {self.version}: fields "
                f"{', '.join('{' + f + '}' for f in PATH_FIELDS[self.version][key])}): fix meta/info.json"
            )
        return path_inside(self.root, fill_path_template(template, values, where), where)

    def _data_path(self, ep: dict[str, Any]) -> Path:
        if self.version == "v2.1":
            e = ep["episode_index"]
            return self._path("data_path", {"episode_chunk": e // self.chunks_size, "episode_index": e})
        where = self._where[ep["episode_index"]]
        return self._path("data_path", {"chunk_index": int_field(need(ep, "data/chunk_index", where), "data/chunk_index", where),
                                        "file_index": int_field(need(ep, "data/file_index", where), "data/file_index", where)})  # fmt: skip

    def _video_path(self, ep: dict[str, Any], key: str) -> Path:
        if self.version == "v2.1":
            e = ep["episode_index"]
            return self._path("video_path", {"episode_chunk": e // self.chunks_size, "video_key": key, "episode_index": e})  # fmt: skip
        where, c, f = (
            self._where[ep["episode_index"]],
            f"videos/{key}/chunk_index",
            f"videos/{key}/file_index",
        )
        return self._path("video_path", {"video_key": key, "chunk_index": int_field(need(ep, c, where), c, where),
                                         "file_index": int_field(need(ep, f, where), f, where)})  # fmt: skip

    def episode(
        self, i: int, cameras: list[str] | None = None, require: tuple[str, ...] = ()
    ) -> LeRobotEpisode:
        """Episode ``i`` (position in :attr:`episodes`): its columns and the frames of ``cameras`` (default all).

        Its rows are checked first (:func:`check_frame_indices`, :func:`check_timestamps`); ``require`` names
        further columns that must be in its data file (e.g. the state and action features).
        """
        pa, pq, _ = require_extra()
        ep = self.episodes[i]
        e_idx = int(ep["episode_index"])
        path = self._data_path(ep)
        if not path.is_file():
            raise MissingPathError(f"episode {e_idx}'s data file {path} is missing")
        try:
            table = pq.read_table(path)
        except pa.ArrowException as e:
            raise LeRobotDatasetError(f"{path} cannot be read as parquet ({e}); re-download it") from e
        images_here = [k for k in (cameras if cameras is not None else self.cameras)
                       if self.features.get(k, {}).get("dtype") == "image"]  # fmt: skip
        needed = ("frame_index", "timestamp", *(["episode_index"] if self.version == "v3.0" else []),
                  *require, *images_here)  # fmt: skip
        missing = [c for c in dict.fromkeys(needed) if c not in table.column_names]
        if missing:
            raise LeRobotDatasetError(
                f"{path} (episode {e_idx}) has no column(s) {missing}; its columns: {table.column_names}. Every "
                "LeRobot data file has timestamp and frame_index (and v3.0 episode_index), and each feature named "
                "in meta/info.json: re-download the dataset, or name another feature"
            )
        if self.version == "v3.0":  # a file holds several episodes: this one's rows
            import pyarrow.compute as pc

            table = table.filter(pc.equal(table.column("episode_index"), e_idx))
        n = table.num_rows
        if n != int(ep["length"]):
            raise LeRobotDatasetError(
                f"episode {e_idx} has {n} rows in {path}, its metadata says {ep['length']}"
            )
        where = f"{path}: episode {e_idx}"
        check_frame_indices(table.column("frame_index").to_numpy(zero_copy_only=False), where)
        ts = table.column("timestamp").to_numpy(zero_copy_only=False).astype(np.float64)
        check_timestamps(ts, self.fps, where)
        columns: dict[str, np.ndarray] = {}
        images: dict[str, np.ndarray] = {}
        for name in table.column_names:
            col = table.column(name).combine_chunks()
            if self.features.get(name, {}).get("dtype") == "image":
                if name in images_here:
                    images[name] = decode_pngs(col, f"{where}, column {name}")
            elif pa.types.is_list(col.type) or pa.types.is_fixed_size_list(col.type):
                import pyarrow.compute as pc

                ragged = (
                    pa.types.is_list(col.type) and len(np.unique(pc.list_value_length(col).to_numpy())) > 1
                )
                if col.null_count or ragged:
                    raise LeRobotDatasetError(
                        f"{where}, column {name}: its rows are not all lists of one length (or some are null); a "
                        "feature has one shape (meta/info.json): re-download or fix the dataset"
                    )
                columns[name] = col.flatten().to_numpy(zero_copy_only=False).reshape(n, -1)
            else:
                columns[name] = col.to_numpy(zero_copy_only=False)
        for key in cameras if cameras is not None else self.cameras:
            if key in images:
                continue
            if self.features.get(key, {}).get("dtype") != "video":
                raise ConfigError(f"{key!r} is not a camera of this dataset; its cameras: {self.cameras}")
            start = float(ep.get(f"videos/{key}/from_timestamp") or 0.0)
            end = ep.get(f"videos/{key}/to_timestamp")
            if end is not None and abs(float(end) - start - n / self.fps) > 1.0 / self.fps:
                # one frame period of slack: LeRobot takes to_timestamp from the encoded video's duration,
                # which a container may round up by up to a frame; a bigger gap is another episode's segment
                raise LeRobotDatasetError(
                    f"{self._where[e_idx]}: episode {e_idx}'s video segment of {key} runs from {start:.4f} s to "
                    f"{float(end):.4f} s ({float(end) - start:.4f} s), expected {n} frames / fps {self.fps:g} = "
                    f"{n / self.fps:.4f} s: the episode metadata does not match its video; re-download the dataset"
                )
            images[key] = decode_video(self._video_path(ep, key), start + ts, self.fps, where=where)
        tasks = ep.get("tasks") or [self.tasks[int(t)] for t in np.unique(columns.get("task_index", []))]
        return LeRobotEpisode(e_idx, list(tasks), columns, images)
