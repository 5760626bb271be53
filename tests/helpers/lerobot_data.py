"""The LeRobot tests' data (tests/test_lerobot.py, tests/test_lerobot_hardening.py): demo episodes whose frames show
which time they are, and a LeRobot v2.1 dataset laid out by hand."""

import json

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from motvla.data.formats import Episode
from motvla.data.lerobot import encode_video


def ramp_episode(i, T=None, hw=32):
    """Demo ``i`` (seeded by it) of ``T`` frames (10 + 3i if not given): each ``hw`` px frame a red ramp level and
    a moving white block of its time, so that a wrong or shifted frame shows; a robot state of 5, actions of 4, a
    privileged state of 6, 3 motion steps and 2 task prompts (the first alternating between two tasks)."""
    rng = np.random.default_rng(i)
    T = T or 10 + 3 * i
    rgb = np.zeros((T, hw, hw, 3), np.uint8)
    for t in range(T):  # a frame per time: a moving block on a ramp, so that a wrong frame shows
        rgb[t, :, :, 0] = 8 * t
        rgb[t, 4 + t % 16 : 12 + t % 16, 6:16] = 255
    return Episode(key=f"demo-{i}", rgb=rgb, state=rng.normal(size=(T, 5)).astype(np.float32),
                   actions=rng.normal(size=(T, 4)).astype(np.float32), step=np.sort(rng.integers(0, 3, T)),
                   step_texts=["Move toward the red cube.", "Grasp the red cube.", "Lift it."],
                   task_prompts=[f"Pick up cube {i % 2}.", "Lift the cube."], env_id="PickCube-v1",
                   control_mode="pd_ee_delta_pos", seed=i, success=True,
                   privileged=rng.normal(size=(T, 6)).astype(np.float32))  # fmt: skip


def write_v21_dataset(root, n=2, T=6):
    """A LeRobot v2.1 dataset as LeRobot 0.2-0.3 wrote it: jsonl meta, one parquet and one mp4 per episode
    (``n`` episodes of ``T`` frames). Returns {episode: (states, actions, frames)} as written."""
    (root / "meta").mkdir(parents=True)
    feats = {"observation.state": {"dtype": "float32", "shape": [3], "names": None},
             "action": {"dtype": "float32", "shape": [2], "names": None},
             "observation.images.top": {"dtype": "video", "shape": [16, 16, 3], "names": ["height", "width", "channels"]},
             **{k: {"dtype": "int64", "shape": [1], "names": None}
                for k in ("frame_index", "episode_index", "index", "task_index")},
             "timestamp": {"dtype": "float32", "shape": [1], "names": None}}  # fmt: skip
    info = {"codebase_version": "v2.1", "fps": 10, "chunks_size": 1000, "features": feats, "total_episodes": n,
            "data_path": "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet",
            "video_path": "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4"}  # fmt: skip
    (root / "meta" / "info.json").write_text(json.dumps(info))
    (root / "meta" / "tasks.jsonl").write_text('{"task_index": 0, "task": "fold the towel"}\n')
    (root / "meta" / "episodes.jsonl").write_text(
        "".join(
            json.dumps({"episode_index": e, "tasks": ["fold the towel"], "length": T}) + "\n"
            for e in range(n)
        )
    )
    want = {}
    for e in range(n):
        rng = np.random.default_rng(e)
        state, action = rng.normal(size=(T, 3)).astype(np.float32), rng.normal(size=(T, 2)).astype(np.float32)
        frames = np.zeros((T, 16, 16, 3), np.uint8)
        for t in range(T):
            frames[t] = 30 * t + 40 * e
        want[e] = (state, action, frames)
        (root / "data" / "chunk-000").mkdir(parents=True, exist_ok=True)
        pq.write_table(pa.table({"observation.state": list(state), "action": list(action),  # variable-size lists
                                 "timestamp": pa.array(np.arange(T) / 10, pa.float32()), "frame_index": list(range(T)),
                                 "episode_index": [e] * T, "index": list(range(e * T, (e + 1) * T)), "task_index": [0] * T}),
                       root / "data" / "chunk-000" / f"episode_{e:06d}.parquet")  # fmt: skip
        encode_video(frames, root / "videos" / "chunk-000" / "observation.images.top" / f"episode_{e:06d}.mp4", 10,
                     "libx264")  # fmt: skip
    return want
