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

A dataset is checked as it is read, and the first thing wrong is named (file, episode, row, value, what was
expected) in a :class:`LeRobotDatasetError` (a ValueError: the CLI prints it as one line):

- ``meta/info.json``: the keys this reader uses (``codebase_version``, ``fps`` > 0, ``features``, ``data_path``,
  ``video_path`` where a feature is a video) and the path templates. ``data_path`` / ``video_path`` are filled by
  :func:`fill_path_template`, which knows only the fields LeRobot's templates use and refuses attribute access or
  indexing in a field (``str.format`` would evaluate ``{chunk_index.__class__}``); the path must stay inside the
  dataset's root.
- each episode's rows: ``frame_index`` is 0, 1, 2, ... in row order (a repeated or missing index would reorder or
  drop frames), and ``timestamp`` is ``frame_index / fps`` within half a frame period
  (:func:`check_timestamps`), and a video's frames lie within half a period of those times, one frame per row.
- the PNG of an image feature and the frames of a video decode.
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import json
import logging
import math
import os
import shutil
import string
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar

import numpy as np

from motvla.locks import LOCK_NAME, TEMP_RE, write_json_atomic

log = logging.getLogger("motvla.data.lerobot")

SUPPORTED_VERSIONS = ("v2.1", "v3.0")
INDEX_COLUMNS = ("timestamp", "frame_index", "episode_index", "index", "task_index")

PATH_FIELDS: dict[str, dict[str, tuple[str, ...]]] = {
    "v2.1": {"data_path": ("episode_chunk", "episode_index"),
             "video_path": ("episode_chunk", "video_key", "episode_index")},
    "v3.0": {"data_path": ("chunk_index", "file_index"),
             "video_path": ("video_key", "chunk_index", "file_index")},
}  # fmt: skip
"""The fields LeRobot fills into ``meta/info.json``'s path templates, per version (``lerobot/datasets/utils.py``:
``DEFAULT_DATA_PATH`` / ``DEFAULT_VIDEO_PATH``); no other field is filled."""

SOURCE_STAMP = "lerobot_source.json"
"""The file in ``motvla data lerobot``'s output that records what it was made from (:func:`source_stamp`) and with
which settings: a rerun compares it with the dataset as it is now."""


class LeRobotDatasetError(ValueError):
    """A LeRobot dataset that cannot be read as it is: a missing or wrong key, column, file, frame or timestamp."""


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


def _need(row: dict[str, Any], key: str, where: str) -> Any:
    """``row[key]``, or an error naming the key and where the row came from."""
    if key not in row or row[key] is None:
        raise LeRobotDatasetError(
            f"{where} has no {key!r} (keys: {sorted(row)}); the dataset is incomplete: re-download it or rewrite "
            "its metadata with LeRobot"
        )
    return row[key]


def _int(value: Any, key: str, where: str, minimum: int = 0) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < minimum:
        raise LeRobotDatasetError(f"{where}: {key} is {value!r}; it must be an integer >= {minimum}")
    return int(value)


# ---------------------------------------------------------------------- path templates


def fill_path_template(template: str, values: dict[str, Any], where: str) -> str:
    """``template`` (``meta/info.json``'s ``data_path`` or ``video_path``) filled with ``values`` only.

    ``str.format`` would also evaluate attribute access and indexing in a field (``{chunk_index.__class__}``,
    ``{video_key[0]}``) and look up any name given; here a field must be one of ``values`` by name, with at most a
    format spec (``{chunk_index:03d}``), and anything else is refused by name.
    """
    try:
        parts = list(string.Formatter().parse(template))
    except ValueError as e:
        raise LeRobotDatasetError(f"{where} {template!r} is not a path template: {e}") from e
    out = []
    known = ", ".join("{" + k + "}" for k in values)
    for literal, field, spec, conversion in parts:
        out.append(literal)
        if field is None:
            continue
        if not field.isidentifier():
            kind = (
                "attribute access" if "." in field else "indexing" if "[" in field else "a positional field"
            )
            raise LeRobotDatasetError(
                f"{where} {template!r} uses {kind} in the field {{{field}}}; a LeRobot path template names its "
                f"fields only ({known}), e.g. {{chunk_index:03d}}: fix the template in meta/info.json"
            )
        if field not in values:
            raise LeRobotDatasetError(
                f"{where} {template!r} uses the unknown field {{{field}}}; this dataset's version fills only "
                f"{known}: fix the template in meta/info.json"
            )
        if conversion is not None or "{" in (spec or ""):
            raise LeRobotDatasetError(
                f"{where} {template!r}: the field {{{field}}} has a conversion or a nested field; only a format "
                "spec such as :03d is allowed: fix the template in meta/info.json"
            )
        try:
            out.append(format(values[field], spec or ""))
        except (ValueError, TypeError) as e:
            raise LeRobotDatasetError(f"{where} {template!r}: the format of {{{field}}} fails: {e}") from e
    return "".join(out)


def path_inside(root: Path, rel: str, where: str) -> Path:
    """``root / rel``, refused when ``rel`` is absolute or climbs out of ``root`` (``..``).

    The check is on the normalised path, not on ``resolve()``: a dataset whose files are symlinks (the Hugging Face
    cache's ``snapshots/<rev>/`` links every file to ``../../blobs/``) is legitimate, while a template that names a
    place outside the dataset is not.
    """
    root_abs = Path(os.path.abspath(root))
    if os.path.isabs(rel):
        raise LeRobotDatasetError(
            f"{where} gives the absolute path {rel!r}; LeRobot's paths are relative to the dataset's root "
            f"{root_abs}: fix the template in meta/info.json"
        )
    full = Path(os.path.normpath(root_abs / rel))
    if not full.is_relative_to(root_abs):
        raise LeRobotDatasetError(
            f"{where} gives {rel!r}, which leads out of the dataset's root {root_abs} (to {full}); LeRobot's paths "
            "stay inside it: fix the template in meta/info.json"
        )
    return full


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
            raise FileNotFoundError(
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
        self.version = str(_need(self.info, "codebase_version", where))
        if self.version not in SUPPORTED_VERSIONS:
            raise ValueError(
                f"{self.root} is a LeRobot {self.version} dataset; this reader knows {SUPPORTED_VERSIONS} (convert it "
                "with LeRobot's own converter first)"
            )
        fps = _need(self.info, "fps", where)
        if isinstance(fps, bool) or not isinstance(fps, (int, float)) or not math.isfinite(fps) or fps <= 0:
            raise LeRobotDatasetError(
                f"{where}: fps is {fps!r}; it must be the frame rate the dataset was recorded at (a number > 0), "
                "as LeRobot writes it: fix meta/info.json"
            )
        self.fps = float(fps)
        self.features: dict[str, dict[str, Any]] = _need(self.info, "features", where)
        if not isinstance(self.features, dict) or not all(
            isinstance(f, dict) for f in self.features.values()
        ):
            raise LeRobotDatasetError(f"{where}: features must map each feature's name to its description")
        self.cameras = [k for k, f in self.features.items() if f.get("dtype") in ("video", "image")]
        self.chunks_size = 1000
        if self.version == "v2.1":
            self.chunks_size = _int(self.info.get("chunks_size", 1000), "chunks_size", where, minimum=1)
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
        pa, pq, _ = _require()
        jsonl = self.root / "meta" / f"{what}.jsonl"
        if self.version == "v2.1" and jsonl.is_file():
            out = {}
            for r, where in _jsonl(jsonl):
                out[_int(_need(r, f"{name}_index", where), f"{name}_index", where)] = _need(r, name, where)
            return out
        path = self.root / "meta" / f"{what}.parquet"
        if not path.is_file():
            alt = f" or meta/{what}.jsonl" if self.version == "v2.1" else ""
            raise FileNotFoundError(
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
            raise ValueError(
                f"meta/{what}.parquet has columns {t.column_names}; expected {name}_index and the text"
            )
        return dict(zip((int(i) for i in idx), t.column(text_cols[0]).to_pylist(), strict=True))

    def _read_episodes(self) -> list[dict[str, Any]]:
        pa, pq, _ = _require()
        rows: list[tuple[dict[str, Any], str]] = []
        if self.version == "v2.1":
            path = self.root / "meta" / "episodes.jsonl"
            if not path.is_file():
                raise FileNotFoundError(
                    f"{self.root} has no meta/episodes.jsonl: the dataset is incomplete (re-download it)"
                )
            rows = list(_jsonl(path))
        else:
            for f in sorted((self.root / "meta" / "episodes").glob("chunk-*/file-*.parquet")):
                try:
                    names = pq.read_schema(f).names
                    t = pq.read_table(f, columns=[c for c in names if not c.startswith("stats/")])
                except pa.ArrowException as e:
                    raise LeRobotDatasetError(f"{f} cannot be read as parquet ({e}); re-download it") from e
                rows.extend((r, f"{f} row {i}") for i, r in enumerate(t.to_pylist()))
        if not rows:
            raise ValueError(f"{self.root}/meta/episodes holds no episode metadata")
        seen: dict[int, str] = {}
        self._where: dict[int, str] = {}
        for r, where in rows:
            e = _int(_need(r, "episode_index", where), "episode_index", where)
            _int(_need(r, "length", where), "length", where, minimum=1)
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
        return self._path("data_path", {"chunk_index": _int(_need(ep, "data/chunk_index", where), "data/chunk_index", where),
                                        "file_index": _int(_need(ep, "data/file_index", where), "data/file_index", where)})  # fmt: skip

    def _video_path(self, ep: dict[str, Any], key: str) -> Path:
        if self.version == "v2.1":
            e = ep["episode_index"]
            return self._path("video_path", {"episode_chunk": e // self.chunks_size, "video_key": key, "episode_index": e})  # fmt: skip
        where, c, f = (
            self._where[ep["episode_index"]],
            f"videos/{key}/chunk_index",
            f"videos/{key}/file_index",
        )
        return self._path("video_path", {"video_key": key, "chunk_index": _int(_need(ep, c, where), c, where),
                                         "file_index": _int(_need(ep, f, where), f, where)})  # fmt: skip

    def episode(
        self, i: int, cameras: list[str] | None = None, require: tuple[str, ...] = ()
    ) -> LeRobotEpisode:
        """Episode ``i`` (position in :attr:`episodes`): its columns and the frames of ``cameras`` (default all).

        Its rows are checked first (:func:`check_frame_indices`, :func:`check_timestamps`); ``require`` names
        further columns that must be in its data file (e.g. the state and action features).
        """
        pa, pq, _ = _require()
        ep = self.episodes[i]
        e_idx = int(ep["episode_index"])
        path = self._data_path(ep)
        if not path.is_file():
            raise FileNotFoundError(f"episode {e_idx}'s data file {path} is missing")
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
            raise ValueError(f"episode {e_idx} has {n} rows in {path}, its metadata says {ep['length']}")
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
                    images[name] = _decode_pngs(col, f"{where}, column {name}")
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
                raise ValueError(f"{key!r} is not a camera of this dataset; its cameras: {self.cameras}")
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


def _jsonl(path: Path):
    """(row, where) of each non-empty line of a JSON-lines file; a line that is not a JSON object is named."""
    for i, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip():
            continue
        try:
            row = json.loads(line)
        except ValueError as e:
            raise LeRobotDatasetError(
                f"{path} line {i} is not valid JSON ({e}); re-download the dataset"
            ) from e
        if not isinstance(row, dict):
            raise LeRobotDatasetError(f"{path} line {i} holds a {type(row).__name__}, not an object")
        yield row, f"{path} line {i}"


def check_frame_indices(frame_index: np.ndarray, where: str) -> None:
    """An episode's ``frame_index`` column must be 0, 1, 2, ... in row order, as LeRobot writes it.

    LeRobot reads an episode as its rows in file order, so a row whose ``frame_index`` is not its position is a
    repeated, missing or out-of-order frame: sorting by it (as this reader once did) silently reorders the states and
    actions when indices repeat. The first such row is named."""
    fi = np.asarray(frame_index)
    bad = np.flatnonzero(fi != np.arange(len(fi)))
    if bad.size:
        r = int(bad[0])
        earlier = np.flatnonzero(fi[:r] == fi[r])
        why = f"it repeats row {earlier[0]}'s" if earlier.size else "out of order, or after a gap"
        raise LeRobotDatasetError(
            f"{where}, row {r}: frame_index {fi[r]}, expected {r} ({why}; an episode's rows are its frames in "
            "order, frame_index 0, 1, 2, ...): the dataset is broken; re-record or re-convert it"
        )


def check_timestamps(ts: np.ndarray, fps: float, where: str) -> None:
    """An episode's ``timestamp`` (checked after its ``frame_index``, so row ``k`` is frame ``k``) must be
    ``k / fps``, as LeRobot writes it, within half a frame period.

    Half a period is where the nearest video frame to a row's time stops being the row's own frame: within it each
    row gets its frame (a video segment's frame ``k`` is at ``from_timestamp + k / fps``); beyond it the row lands
    in another frame's slot (timestamps at half speed repeat frames and leave the second half of the video unused).
    LeRobot's own check (1e-4 s between consecutive rows) is stricter than choosing frames needs and would refuse
    datasets recorded with clock jitter that still convert right.
    """
    ts = np.asarray(ts, np.float64)
    half = 0.5 / fps
    expected = np.arange(len(ts)) / fps
    bad = np.flatnonzero(~(np.abs(ts - expected) < half))  # NaN is bad too
    if bad.size:
        r = int(bad[0])
        raise LeRobotDatasetError(
            f"{where}, row {r}: timestamp {ts[r]:.4f} s, expected {expected[r]:.4f} s (frame_index {r} / fps "
            f"{fps:g}) within half a frame period ({half:.4f} s): the timestamps do not match the fps in "
            "meta/info.json; fix fps or the timestamps (or re-record the dataset)"
        )


def _decode_pngs(col, where: str) -> np.ndarray:
    from PIL import Image

    out = []
    for r, item in enumerate(col.to_pylist()):
        data = item.get("bytes") if isinstance(item, dict) else item
        if not data:
            raise LeRobotDatasetError(
                f"{where}, row {r}: no image bytes (an image feature holds each frame's PNG in the parquet); "
                "re-download the dataset"
            )
        try:
            with Image.open(io.BytesIO(data)) as im:
                out.append(np.asarray(im.convert("RGB")))
        # PIL raises UnidentifiedImageError (an OSError) for bytes that are no image, OSError / ValueError /
        # SyntaxError for truncated or malformed ones
        except (OSError, ValueError, SyntaxError) as e:
            raise LeRobotDatasetError(
                f"{where}, row {r}: the image cannot be decoded ({e}); the dataset is corrupt: re-download it"
            ) from e
    if len({f.shape for f in out}) > 1:
        raise LeRobotDatasetError(
            f"{where}: the images are not all of one size ({sorted({f.shape for f in out})})"
        )
    return np.stack(out)


def decode_video(path: Path, times: np.ndarray, fps: float, where: str | None = None) -> np.ndarray:
    """The frames of ``path`` at ``times`` (seconds), (T, H, W, 3) uint8: each the decoded frame nearest its time,
    refused if none is within half a frame period, or if two rows would get the same frame (``where`` names the
    episode in errors)."""
    _, _, av = _require()
    if not Path(path).is_file():
        raise FileNotFoundError(f"the video {path} is missing")
    if not (math.isfinite(fps) and fps > 0):
        raise ValueError(f"decode_video needs fps > 0, got {fps}")
    times = np.asarray(times, np.float64)
    where = where or str(path)
    half = 0.5 / fps
    lo, hi = float(times.min()) - half, float(times.max()) + half
    got_t, got_f = [], []
    try:
        with av.open(str(path)) as container:
            if not container.streams.video:
                raise LeRobotDatasetError(f"{path} has no video stream; re-download the dataset")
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
    except av.error.FFmpegError as e:
        raise LeRobotDatasetError(
            f"{path} cannot be decoded ({e}) while reading {where}: the video is corrupt or truncated; re-download "
            "the dataset (or re-encode the video)"
        ) from e
    if not got_t:
        raise LeRobotDatasetError(
            f"{path}: {where}: the video has no frames between {lo:.3f} s and {hi:.3f} s (the episode's times): it "
            "is shorter than its episodes; re-download the dataset"
        )
    got = np.asarray(got_t)
    pick = np.abs(got[None, :] - times[:, None]).argmin(1)
    dist = np.abs(got[pick] - times)
    far = np.flatnonzero(dist > half + 1e-6)
    if far.size:
        r = int(far[0])
        raise LeRobotDatasetError(
            f"{path}: {where}, row {r}: no frame of the video within half a frame period of its time "
            f"{times[r]:.4f} s (nearest {got[pick[r]]:.4f} s, fps {fps:g}): the video does not cover the episode"
        )
    again = np.flatnonzero(np.diff(pick) <= 0)
    if again.size:
        r = int(again[0]) + 1
        raise LeRobotDatasetError(
            f"{path}: {where}, rows {r - 1} and {r} (times {times[r - 1]:.4f} s and {times[r]:.4f} s) get the video "
            f"frame at {got[pick[r]]:.4f} s {'both' if pick[r] == pick[r - 1] else 'in reverse order'}: the "
            "timestamps do not follow the video's frames; fix the timestamps or the fps"
        )
    return np.stack([got_f[i] for i in pick])


# ---------------------------------------------------------------------- output directories


T = TypeVar("T")


def _entries(d: Path) -> list[str]:
    """What a directory holds besides motvla's lock and hidden temporary files (``.<name>.tmp-<pid>-<hex>``; a
    user's ``notes.tmp`` counts: replacing the directory would delete it)."""
    if not d.is_dir():
        return []
    return sorted(e for e in os.listdir(d) if e != LOCK_NAME and not (e.startswith(".") and TEMP_RE.match(e)))


def _refuse_overlap(src: Path, out: Path, src_name: str) -> None:
    """``--out`` equal to, inside or around the input: replacing it would delete or mix the input."""
    s, o = src.resolve(), out.resolve()
    if o == s or o.is_relative_to(s) or s.is_relative_to(o):
        rel = "is" if o == s else "is inside" if o.is_relative_to(s) else "contains"
        raise ValueError(
            f"--out {out} {rel} the input {src_name} {src}; writing there would replace or mix into the "
            "input: pass an --out outside it"
        )


def replace_dir(out: Path, build: Callable[[Path], T], what: str, ours: tuple[str, ...],
                is_ours: Callable[[Path], bool]) -> tuple[T, str]:  # fmt: skip
    """Writes ``out`` whole: ``build(tmp)`` fills a new directory beside it (same parent, so the rename is atomic),
    which then takes ``out``'s place; a reader sees the old directory or the new one, never a mix, and a failed
    build leaves ``out`` as it was.

    ``out`` may be missing, empty, or an earlier output of the same command (``is_ours(out)``, holding only the
    names ``ours``), which is replaced. Any other non-empty directory is refused: it may hold someone's files.
    ``out`` is locked (:class:`~motvla.locks.OutputLock`) from the check to the swap; the lock file is linked into
    the new directory before the swap, so the lock stands throughout. Returns ``build``'s result and a note saying
    which it was (new, replaced).
    """
    out = Path(out)
    if out.is_symlink():  # the directory it points to is replaced, not the link
        out = out.resolve()
    if Path.cwd().resolve().is_relative_to(out.resolve()):
        raise ValueError(
            f"--out {out} is or contains the current directory {Path.cwd()}, which replacing it would "
            "delete from under this shell: run from elsewhere, or pass another --out"
        )
    if out.exists() and not out.is_dir():
        raise NotADirectoryError(f"--out {out} is a file; pass a directory (new, or an earlier output)")
    created = not out.exists()
    try:
        return _swap_in(out, build, what, ours, is_ours, created)
    except BaseException:
        if created:  # the directory the lock made, now empty: left as it was, absent
            with contextlib.suppress(OSError):
                out.rmdir()
        raise


def _swap_in(out: Path, build: Callable[[Path], T], what: str, ours: tuple[str, ...],
             is_ours: Callable[[Path], bool], created: bool) -> tuple[T, str]:  # fmt: skip
    from motvla.locks import OutputLock, temp_path

    lock = OutputLock(out, what=what)
    with lock:
        held = _entries(out)
        if held and not (set(held) <= set(ours) and is_ours(out)):
            foreign = [e for e in held if e not in ours] or held
            raise ValueError(
                f"--out {out} is not empty and is not an earlier output of {what} (it holds "
                f"{', '.join(foreign[:5])}{' ...' if len(foreign) > 5 else ''}); {what} replaces only its own "
                f"earlier output and never writes beside other files: pass a new or empty directory, or remove {out}"
            )
        _remove_stale_builds(out, what)
        tmp = temp_path(out)
        tmp.mkdir()
        try:
            result = build(tmp)
            try:
                os.link(lock.path, tmp / LOCK_NAME)
            except OSError:  # a file system without hard links: a copy holds the same token
                shutil.copyfile(lock.path, tmp / LOCK_NAME)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        trash = temp_path(out)
        os.rename(out, trash)
        try:
            os.rename(tmp, out)
        except OSError as e:
            # out reappeared between the two renames: only a writer that ignores the lock does that
            raise OSError(
                f"{out} reappeared while it was being replaced ({e}); the new output is in {tmp}, the "
                f"earlier one in {trash}: move the one you want to {out}"
            ) from e
        shutil.rmtree(trash, ignore_errors=True)
    note = "new directory" if created else "written into the empty directory" if not held else "replaced the earlier output whole"  # fmt: skip
    return result, note


def _remove_stale_builds(out: Path, what: str) -> None:
    """The temporary directories a killed writer of ``out`` left beside it (``.<name>.tmp-<pid>-<hex>``): with
    ``out`` locked no live writer owns one."""
    prefix = f".{out.name}.tmp-"
    for e in os.scandir(out.parent):
        if e.name.startswith(prefix) and TEMP_RE.match(e.name) and e.is_dir(follow_symlinks=False):
            log.warning("[%s] removing %s, left by an earlier run that was killed", what, e.path)
            shutil.rmtree(e.path, ignore_errors=True)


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
        raise ValueError(
            f"--vqa_stride must be an integer >= 1 (one robot VQA sample every N frames), got {vqa_stride}"
        )
    if image_size is not None and image_size < 1:
        raise ValueError(
            f"--image_size must be >= 1 (or left out to keep the frames' size), got {image_size}"
        )
    if val_episodes is not None and val_episodes < 0:
        raise ValueError(f"--val_episodes must be >= 0, got {val_episodes}")
    ds = LeRobotDataset(repo_dir)
    out = Path(out)
    _refuse_overlap(ds.root, out, "dataset")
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
        out, build, "motvla data lerobot", ("episodes", "vqa", SOURCE_STAMP), _was_converted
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
    motion steps as subtasks (``subtask_index``).

    ``out`` is written whole (:func:`replace_dir`): a new or empty directory, or an earlier export (its
    ``meta/info.json`` names what it was exported from), which is replaced, so no file of the earlier export is left
    beside the new ones; any other non-empty directory is refused, and so is an ``out`` equal to, inside or around
    ``ep_dir``."""
    from motvla.data.shards import read_episodes

    pa, pq, _ = _require()
    out = Path(out)
    if isinstance(fps, bool) or not isinstance(fps, (int, float)) or not math.isfinite(fps) or fps <= 0:
        raise ValueError(f"--fps must be the frame rate of the episodes (a number > 0), got {fps}")
    _refuse_overlap(Path(ep_dir), out, "episode shard set")
    cam = "observation.images.base"

    def build(out: Path) -> None:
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

    replace_dir(out, build, "motvla data to-lerobot", ("meta", "data", "videos"), _was_exported)
    return out


def _was_exported(out: Path) -> bool:
    """An earlier ``motvla data to-lerobot`` output: its info.json names the shard set it was exported from."""
    try:
        info = json.loads((out / "meta" / "info.json").read_text())
        return "exported_from" in info.get("motvla", {})
    except (OSError, ValueError, AttributeError, TypeError):
        return False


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
