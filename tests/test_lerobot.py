"""LeRobot datasets: the demos' episodes written in LeRobot's v3.0 layout and read back (frames, states, actions,
tasks, motion steps as subtasks), a v2.1 dataset laid out by hand converted, and bad datasets named."""

import json

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from motvla.data.formats import EPISODE_FORMAT, Episode
from motvla.data.lerobot import LeRobotDataset, convert, encode_video, export
from motvla.data.shards import load_manifest, read_episodes, write_shards


def _episode(i, T=None, hw=32):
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


@pytest.fixture
def demos(tmp_path):
    d = tmp_path / "demos"
    write_shards(d, _episode, 4, fmt=EPISODE_FORMAT, prefix="demo", samples_per_shard=2, progress=False)
    return d


def test_lossless_export_and_conversion_round_trip(demos, tmp_path):
    out = export(demos, tmp_path / "lr", video=False, progress=False)
    info = json.loads((out / "meta" / "info.json").read_text())
    assert info["codebase_version"] == "v3.0" and info["total_episodes"] == 4 and info["total_tasks"] == 2
    assert info["total_frames"] == sum(len(_episode(i).actions) for i in range(4))
    assert info["features"]["observation.images.base"]["dtype"] == "image"
    ds = LeRobotDataset(out)
    assert ds.tasks == {0: "Pick up cube 0.", 1: "Pick up cube 1."}
    used = {_episode(i).step_texts[s] for i in range(4) for s in _episode(i).step}
    assert set(ds.subtasks.values()) == used and len(ds.subtasks) == len(used)  # one subtask per motion step
    for i in range(4):
        e, src = ds.episode(i), _episode(i)
        np.testing.assert_array_equal(e.images["observation.images.base"], src.rgb)
        np.testing.assert_array_equal(e.columns["observation.state"], src.state)
        np.testing.assert_array_equal(e.columns["action"], src.actions)
        np.testing.assert_array_equal(e.columns["observation.environment_state"], src.privileged)
        assert e.tasks == [src.task_prompts[0]]
        assert [ds.subtasks[int(s)] for s in e.columns["subtask_index"]] == [
            src.step_texts[s] for s in src.step
        ]
    summary = convert(out, tmp_path / "back", env_state_key="observation.environment_state", val_episodes=1,
                      progress=False)  # fmt: skip
    assert summary["train"] == 3 and summary["val"] == 1 and summary["vqa"]
    back = {
        ep.seed: ep
        for split in ("train", "val")
        for ep in read_episodes(tmp_path / "back" / "episodes" / split)
    }
    for i, ep in back.items():
        src = _episode(i)
        np.testing.assert_array_equal(ep.rgb, src.rgb)
        np.testing.assert_array_equal(ep.actions, src.actions)
        np.testing.assert_array_equal(ep.privileged, src.privileged)
        assert [ep.step_texts[s] for s in ep.step] == [
            src.step_texts[s] for s in src.step
        ]  # the motion steps
        assert ep.task_prompts == [src.task_prompts[0]]
    m = load_manifest(tmp_path / "back" / "episodes" / "train")
    assert m["codebase_version"] == "v3.0" and "state" in m["stats"]  # ready for stage 2
    vqa = load_manifest(tmp_path / "back" / "vqa" / "train")
    assert vqa["num_samples"] == sum(
        -(-len(back[i].step) // 2) for i in (1, 2, 3)
    )  # stride 2 over 3 episodes


def test_video_export_as_lerobot_records_it(demos, tmp_path):
    out = export(demos, tmp_path / "lr", video=True, progress=False)
    info = json.loads((out / "meta" / "info.json").read_text())
    cam = info["features"]["observation.images.base"]
    assert cam["dtype"] == "video" and cam["info"]["video.codec"] == "av1" and cam["shape"] == [32, 32, 3]
    assert (out / "videos" / "observation.images.base" / "chunk-000" / "file-000.mp4").is_file()
    ep_meta = pq.read_table(out / "meta" / "episodes" / "chunk-000" / "file-000.parquet").to_pylist()
    # episodes back to back in one video file, each from where the one before ended
    assert ep_meta[1]["videos/observation.images.base/from_timestamp"] == pytest.approx(
        ep_meta[0]["videos/observation.images.base/to_timestamp"]
    )
    ds = LeRobotDataset(out)
    for i in (0, 3):  # the first and the last episode of the file: the frames matched by timestamp
        got = ds.episode(i).images["observation.images.base"].astype(float)
        src = _episode(i).rgb.astype(float)
        mse = ((got - src) ** 2).mean()
        # AV1 at crf 30 is lossy; a frame off by one would differ by the ramp (8 levels) and the block (16 px)
        psnr = 10 * np.log10(255**2 / mse)
        assert psnr > 30, psnr
        np.testing.assert_array_equal(ds.episode(i).columns["action"], _episode(i).actions)


def _v21(root, n=2, T=6):
    """A LeRobot v2.1 dataset as LeRobot 0.2-0.3 wrote it: jsonl meta, one parquet and one mp4 per episode."""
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


def test_a_v21_dataset_converts(tmp_path):
    want = _v21(tmp_path / "towel")
    summary = convert(tmp_path / "towel", tmp_path / "out", val_episodes=0, image_size=8, progress=False)
    assert summary["train"] == 2 and "vqa" not in summary  # no per-frame language: no robot VQA
    eps = {ep.seed: ep for ep in read_episodes(tmp_path / "out" / "episodes" / "train")}
    for e, (state, action, frames) in want.items():
        np.testing.assert_array_equal(eps[e].state, state)
        np.testing.assert_array_equal(eps[e].actions, action)
        assert eps[e].rgb.shape == (6, 8, 8, 3)  # resized as asked
        assert (
            np.abs(eps[e].rgb.mean(axis=(1, 2, 3)) - frames.mean(axis=(1, 2, 3))).max() < 4
        )  # the right frames
        assert eps[e].task_prompts == ["fold the towel"] and eps[e].step_texts == ["fold the towel"]


def test_the_commands(tmp_path, demos, capsys):
    from motvla.cli import main

    main(["data", "to-lerobot", "--episodes", str(demos), "--out", str(tmp_path / "lr"), "--video", "false"])
    main(
        [
            "data",
            "lerobot",
            "--repo_dir",
            str(tmp_path / "lr"),
            "--out",
            str(tmp_path / "back"),
            "--val_episodes",
            "1",
        ]
    )
    assert json.loads(capsys.readouterr().out.split("\n", 1)[1])["train"] == 3


def test_bad_datasets_are_named(tmp_path, demos):
    with pytest.raises(FileNotFoundError, match=r"no meta/info.json"):
        LeRobotDataset(tmp_path)
    out = export(demos, tmp_path / "lr", video=False, progress=False)
    with pytest.raises(ValueError, match=r"'observation.images.wrist' is not one of the dataset's cameras"):
        convert(out, tmp_path / "x", camera="observation.images.wrist", progress=False)
    with pytest.raises(ValueError, match=r"'observation.joints' is not a feature"):
        convert(out, tmp_path / "x", state_key="observation.joints", progress=False)
    info = json.loads((out / "meta" / "info.json").read_text())
    (out / "meta" / "info.json").write_text(json.dumps({**info, "codebase_version": "v1.6"}))
    with pytest.raises(ValueError, match=r"LeRobot v1.6 dataset"):
        LeRobotDataset(out)
    (out / "meta" / "info.json").write_text(json.dumps(info))
    (out / "data" / "chunk-000" / "file-000.parquet").unlink()
    with pytest.raises(FileNotFoundError, match=r"data file .* is missing"):
        LeRobotDataset(out).episode(0)
