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

from motvla.data.lerobot.convert import SOURCE_STAMP, convert, source_stamp
from motvla.data.lerobot.export import export
from motvla.data.lerobot.media import (
    INDEX_COLUMNS,
    SUPPORTED_VERSIONS,
    LeRobotDatasetError,
    check_frame_indices,
    check_timestamps,
    decode_video,
    encode_video,
)
from motvla.data.lerobot.reading import LeRobotDataset, LeRobotEpisode
from motvla.data.lerobot.templates import fill_path_template, path_inside

__all__ = [
    "INDEX_COLUMNS",
    "SOURCE_STAMP",
    "SUPPORTED_VERSIONS",
    "LeRobotDataset",
    "LeRobotDatasetError",
    "LeRobotEpisode",
    "check_frame_indices",
    "check_timestamps",
    "convert",
    "decode_video",
    "encode_video",
    "export",
    "fill_path_template",
    "path_inside",
    "source_stamp",
]
