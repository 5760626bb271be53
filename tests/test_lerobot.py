"""LeRobot datasets: the demos' episodes written in LeRobot's v3.0 layout and read back (frames, states, actions,
tasks, motion steps as subtasks), a v2.1 dataset laid out by hand converted, and bad datasets named."""

import json

import numpy as np
import pyarrow.parquet as pq
import pytest

from helpers.lerobot_data import ramp_episode, write_v21_dataset
from motvla.data.formats import EPISODE_FORMAT
from motvla.data.lerobot import LeRobotDataset, convert, export
from motvla.data.shards import load_manifest, read_episodes, write_shards


@pytest.fixture
def demos(tmp_path):
    d = tmp_path / "demos"
    write_shards(d, ramp_episode, 4, fmt=EPISODE_FORMAT, prefix="demo", samples_per_shard=2, progress=False)
    return d


def test_lossless_export_and_conversion_round_trip(demos, tmp_path):
    out = export(demos, tmp_path / "lr", video=False, progress=False)
    info = json.loads((out / "meta" / "info.json").read_text())
    assert info["codebase_version"] == "v3.0" and info["total_episodes"] == 4 and info["total_tasks"] == 2
    assert info["total_frames"] == sum(len(ramp_episode(i).actions) for i in range(4))
    assert info["features"]["observation.images.base"]["dtype"] == "image"
    ds = LeRobotDataset(out)
    assert ds.tasks == {0: "Pick up cube 0.", 1: "Pick up cube 1."}
    used = {ramp_episode(i).step_texts[s] for i in range(4) for s in ramp_episode(i).step}
    assert set(ds.subtasks.values()) == used and len(ds.subtasks) == len(used)  # one subtask per motion step
    for i in range(4):
        e, src = ds.episode(i), ramp_episode(i)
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
        src = ramp_episode(i)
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
        src = ramp_episode(i).rgb.astype(float)
        mse = ((got - src) ** 2).mean()
        # AV1 at crf 30 is lossy; a frame off by one would differ by the ramp (8 levels) and the block (16 px)
        psnr = 10 * np.log10(255**2 / mse)
        assert psnr > 30, psnr
        np.testing.assert_array_equal(ds.episode(i).columns["action"], ramp_episode(i).actions)


def test_a_v21_dataset_converts(tmp_path):
    want = write_v21_dataset(tmp_path / "towel")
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

    main(["data", "to-lerobot", "--shards", str(demos), "--out", str(tmp_path / "lr"), "--video", "false"])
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
