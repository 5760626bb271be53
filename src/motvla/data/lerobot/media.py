"""The LeRobot format's constants and checks shared by reading and writing: the error class, the row and
index checks, frames decoded from PNG bytes and videos and encoded back (pyarrow and PyAV: the ``lerobot`` extra)."""

from __future__ import annotations

import io
import json
import logging
import math
import os
from pathlib import Path
from typing import Any

import numpy as np

from motvla.core.errors import DataError, MissingExtraError, MissingPathError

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


class LeRobotDatasetError(DataError):
    """A LeRobot dataset that cannot be read as it is: a missing or wrong key, column, file, frame or timestamp."""


def require_extra():
    try:
        import av
        import pyarrow
        import pyarrow.parquet
    except ImportError as e:
        raise MissingExtraError(
            f"LeRobot datasets need the lerobot extra: pip install -e '.[lerobot]' ({e})"
        ) from e
    return pyarrow, pyarrow.parquet, av


def need(row: dict[str, Any], key: str, where: str) -> Any:
    """``row[key]``, or an error naming the key and where the row came from."""
    if key not in row or row[key] is None:
        raise LeRobotDatasetError(
            f"{where} has no {key!r} (keys: {sorted(row)}); the dataset is incomplete: re-download it or rewrite "
            "its metadata with LeRobot"
        )
    return row[key]


def int_field(value: Any, key: str, where: str, minimum: int = 0) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < minimum:
        raise LeRobotDatasetError(f"{where}: {key} is {value!r}; it must be an integer >= {minimum}")
    return int(value)


def read_jsonl(path: Path):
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


def decode_pngs(col, where: str) -> np.ndarray:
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
    _, _, av = require_extra()
    if not Path(path).is_file():
        raise MissingPathError(f"the video {path} is missing")
    if not (math.isfinite(fps) and fps > 0):
        raise LeRobotDatasetError(f"decode_video needs fps > 0, got {fps}")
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


def encode_png(frame: np.ndarray) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(frame).save(buf, format="PNG")
    return buf.getvalue()


def encode_video(frames: np.ndarray, path: Path, fps: float, vcodec: str = "libsvtav1") -> None:
    """(N, H, W, 3) uint8 frames -> an mp4 as LeRobot encodes them (AV1, yuv420p, a keyframe every 2 frames)."""
    from fractions import Fraction

    _, _, av = require_extra()
    os.environ.setdefault("SVT_LOG", "1")  # SVT-AV1's banner and info lines off; its errors still show
    path.parent.mkdir(parents=True, exist_ok=True)
    H, W = frames.shape[1:3]
    if H % 2 or W % 2:
        raise DataError(f"yuv420p video needs even frame sides, got {W}x{H}")
    with av.open(str(path), "w") as container:
        stream = container.add_stream(vcodec, rate=Fraction(fps).limit_denominator(1000),
                                      options={"g": "2", "crf": "30"} if "av1" in vcodec else {"g": "2"})  # fmt: skip
        stream.width, stream.height, stream.pix_fmt = W, H, "yuv420p"
        for f in frames:
            for packet in stream.encode(av.VideoFrame.from_ndarray(f, format="rgb24")):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)
