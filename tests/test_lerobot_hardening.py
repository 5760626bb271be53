"""LeRobot import/export with broken datasets and occupied output directories (issue #33): timestamps and frame
indices checked and the first bad row named, path templates filled with LeRobot's own fields only and kept inside
the dataset, missing keys / columns / corrupt frames named, and every output directory written whole.

One small dataset of each kind (PNG frames in the parquet, AV1 video) is exported once per module; a test breaks a
copy of it."""

import json
import os
import shutil
from types import SimpleNamespace

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from helpers.lerobot_data import ramp_episode, write_v21_dataset
from motvla.data.formats import EPISODE_FORMAT
from motvla.data.lerobot import LeRobotDataset, convert, decode_video, export
from motvla.data.shards import read_episodes, write_shards

DATA = ("data", "chunk-000", "file-000.parquet")
EPISODES = ("meta", "episodes", "chunk-000", "file-000.parquet")
VIDEO = ("videos", "observation.images.base", "chunk-000", "file-000.mp4")
FPS = 20.0  # export's default


@pytest.fixture(scope="module")
def made(tmp_path_factory):
    root = tmp_path_factory.mktemp("lerobot_hardening")
    demos = root / "demos"
    write_shards(
        demos, ramp_episode, 4, fmt=EPISODE_FORMAT, prefix="demo", samples_per_shard=2, progress=False
    )
    img = export(demos, root / "img", video=False, progress=False)
    vid = export(demos, root / "vid", video=True, progress=False)
    return SimpleNamespace(demos=demos, img=img, vid=vid)


def _copy(src, tmp_path, name="ds"):
    return shutil.copytree(src, tmp_path / name)


def _edit_table(path, edit):
    """Rewrites the parquet file ``path`` in place with ``edit(columns) -> columns`` (a dict of arrow arrays)."""
    t = pq.read_table(path)
    cols = edit({n: t.column(n) for n in t.column_names})
    pq.write_table(pa.table(cols), path)


def _edit_info(ds, **changes):
    """meta/info.json with ``changes`` (a value of None drops the key)."""
    path = ds / "meta" / "info.json"
    info = json.loads(path.read_text())
    for k, v in changes.items():
        if v is None:
            info.pop(k, None)
        else:
            info[k] = v
    path.write_text(json.dumps(info))


def _files(d):
    return sorted(str(p.relative_to(d)) for p in d.rglob("*"))


# ---------------------------------------------------------------------- timestamps and frame indices


@pytest.mark.parametrize("kind", ["img", "vid"])
def test_timestamps_at_another_rate_are_named(made, tmp_path, kind):
    """Timestamps at half the rate fps says: the video would give each frame twice and never reach the second
    half of an episode; the first row off by half a frame period or more is named (row 1 is exactly half a period
    off, which float32 rounding puts on either side, so row 1 or 2)."""
    ds = _copy(getattr(made, kind), tmp_path)
    _edit_table(ds.joinpath(*DATA), lambda c: {**c, "timestamp": pa.array(c["timestamp"].to_numpy() * 0.5)})
    with pytest.raises(
        ValueError, match=r"episode 0, row [12]: timestamp 0\.0[25]\d* s, expected 0\.[01]\d* s"
    ):
        convert(ds, tmp_path / "out", val_episodes=0, progress=False)
    assert not (tmp_path / "out").exists()  # nothing written


def test_timestamps_within_half_a_period_convert(made, tmp_path):
    """Clock jitter of up to 0.4 of a frame period (a real recording's) is no reason to refuse: each row still gets
    its own video frame."""
    ds = _copy(made.vid, tmp_path)
    rng = np.random.default_rng(0)

    def jitter(c):
        ts = c["timestamp"].to_numpy()
        return {**c, "timestamp": pa.array(ts + rng.uniform(-0.4, 0.4, len(ts)) / FPS, pa.float32())}

    _edit_table(ds.joinpath(*DATA), jitter)
    got = LeRobotDataset(ds).episode(3).images["observation.images.base"].astype(float)
    # AV1 at crf 30 is lossy (test_lerobot: > 30 dB); a frame off by one differs by the ramp and the moving block
    assert 10 * np.log10(255**2 / ((got - ramp_episode(3).rgb) ** 2).mean()) > 30


@pytest.mark.parametrize(
    "frame_index, message",
    [
        (
            lambda n: np.zeros(n, np.int64),
            r"episode 0, row 1: frame_index 0, expected 1 \(it repeats row 0's",
        ),
        (lambda n: np.arange(n)[::-1].copy(), r"episode 0, row 0: frame_index 9, expected 0 \(out of order"),
    ],
    ids=["all-equal", "reversed"],
)
def test_frame_indices_out_of_order_are_named(made, tmp_path, frame_index, message):
    """All-equal frame indices used to reorder the states and actions silently (an unstable argsort); the rows of an
    episode are its frames in order, so the first row whose frame_index is not its position is named."""
    ds = _copy(made.img, tmp_path)

    def edit(c):
        ep = c["episode_index"].to_numpy()
        fi = c["frame_index"].to_numpy().copy()
        for e in np.unique(ep):
            fi[ep == e] = frame_index(int((ep == e).sum()))
        return {**c, "frame_index": pa.array(fi)}

    _edit_table(ds.joinpath(*DATA), edit)
    with pytest.raises(ValueError, match=message):
        convert(ds, tmp_path / "out", val_episodes=0, progress=False)


def test_two_rows_on_one_video_frame_are_refused(made):
    """Two times nearer to one decoded frame than to any other would give two rows the same picture."""
    with pytest.raises(ValueError, match=r"rows 0 and 1 .* get the video frame at 0\.0+ s both"):
        decode_video(made.vid.joinpath(*VIDEO), np.array([0.0, 0.01]), FPS)
    assert decode_video(made.vid.joinpath(*VIDEO), np.arange(3) / FPS, FPS).shape == (3, 32, 32, 3)


def test_a_video_segment_of_the_wrong_length_is_named(made, tmp_path):
    """Episode 1's segment starting where episode 0's does: its frames would be episode 0's."""
    ds = _copy(made.vid, tmp_path)
    key = "videos/observation.images.base/from_timestamp"
    _edit_table(ds.joinpath(*EPISODES), lambda c: {**c, key: pa.array([0.0] * len(c[key]))})
    with pytest.raises(ValueError, match=r"episode 1's video segment .* from 0\.0000 s to 1\.1500 s"):
        convert(ds, tmp_path / "out", val_episodes=0, progress=False)


# ---------------------------------------------------------------------- path templates


@pytest.mark.parametrize(
    "template, message",
    [
        ("data/chunk-{chunk_index.__class__.__mro__}/file-{file_index:03d}.parquet", r"attribute access in the field \{chunk_index.__class__.__mro__\}"),
        ("data/chunk-{chunk_index[0]}/file-{file_index:03d}.parquet", r"indexing in the field \{chunk_index\[0\]\}"),
        ("data/{split}/file-{file_index:03d}.parquet", r"unknown field \{split\}; .* \{chunk_index\}, \{file_index\}"),
        ("../outside/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet", r"leads out of the dataset's root"),
        ("ABS/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet", r"gives the absolute path"),
    ],
    ids=["attribute", "index", "unknown-field", "dotdot", "absolute"],
)  # fmt: skip
def test_data_path_templates_are_restricted(made, tmp_path, template, message):
    """A template is filled with LeRobot's fields only, and its path stays in the dataset: a data file placed outside
    (which the old reader read) is not reached."""
    ds = _copy(made.img, tmp_path)
    outside = tmp_path / "outside" / "chunk-000"
    outside.mkdir(parents=True)
    shutil.copy(ds.joinpath(*DATA), outside / "file-000.parquet")
    _edit_info(ds, data_path=template.replace("ABS", str(tmp_path / "outside")))
    with pytest.raises(ValueError, match=message):
        LeRobotDataset(ds).episode(0)


def test_video_path_and_v21_templates_are_restricted(made, tmp_path):
    ds = _copy(made.vid, tmp_path)
    _edit_info(ds, video_path="videos/{video_key.__init__.__globals__}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4")  # fmt: skip
    with pytest.raises(
        ValueError, match=r"video_path .* attribute access in the field \{video_key\.__init__"
    ):
        LeRobotDataset(ds).episode(0)
    # a video placed outside the dataset (which the old reader decoded) is not reached
    outside = tmp_path / "outside" / "observation.images.base" / "chunk-000"
    outside.mkdir(parents=True)
    shutil.copy(next((ds / "videos").rglob("*.mp4")), outside / "file-000.mp4")
    for template, message in (
        ("../outside/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4", r"leads out of the dataset's root"),
        (str(tmp_path / "outside") + "/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4", r"gives the absolute path"),
    ):  # fmt: skip
        _edit_info(ds, video_path=template)
        with pytest.raises(ValueError, match=r"video_path .*" + message):
            LeRobotDataset(ds).episode(0)
    write_v21_dataset(
        tmp_path / "towel", n=1, T=4
    )  # v2.1 fills {episode_chunk}, {episode_index}: v3.0's {chunk_index} is unknown
    _edit_info(
        tmp_path / "towel", data_path="data/chunk-{chunk_index:03d}/episode_{episode_index:06d}.parquet"
    )
    with pytest.raises(
        ValueError, match=r"unknown field \{chunk_index\}; .* \{episode_chunk\}, \{episode_index\}"
    ):
        LeRobotDataset(tmp_path / "towel").episode(0)


# ---------------------------------------------------------------------- missing keys, bad values, corrupt frames


@pytest.mark.parametrize(
    "changes, message",
    [
        ({"fps": None}, r"info\.json has no 'fps'"),
        ({"fps": 0}, r"fps is 0; it must be the frame rate"),
        ({"fps": -5}, r"fps is -5; it must be the frame rate"),
        ({"features": None}, r"info\.json has no 'features'"),
        ({"codebase_version": None}, r"info\.json has no 'codebase_version'"),
        ({"data_path": None}, r"data_path is None; it must be the path template of the data files"),
    ],
    ids=["no-fps", "fps-0", "fps-negative", "no-features", "no-version", "no-data_path"],
)
def test_bad_info_json_is_named(made, tmp_path, changes, message):
    ds = _copy(made.img, tmp_path)
    _edit_info(ds, **changes)
    with pytest.raises(ValueError, match=message):
        convert(ds, tmp_path / "out", progress=False)


@pytest.mark.parametrize(
    "column, message",
    [
        ("frame_index", r"has no column\(s\) \['frame_index'\]"),
        ("action", r"has no column\(s\) \['action'\]"),
    ],
)
def test_missing_data_columns_are_named(made, tmp_path, column, message):
    ds = _copy(made.img, tmp_path)
    _edit_table(ds.joinpath(*DATA), lambda c: {k: v for k, v in c.items() if k != column})
    with pytest.raises(ValueError, match=message + r".*re-download the dataset"):
        convert(ds, tmp_path / "out", progress=False)


def test_missing_metadata_is_named(made, tmp_path):
    ds = _copy(made.img, tmp_path)
    _edit_table(ds.joinpath(*EPISODES), lambda c: {k: v for k, v in c.items() if k != "length"})
    with pytest.raises(ValueError, match=r"file-000\.parquet row 0 has no 'length'"):
        LeRobotDataset(ds)
    (ds / "meta" / "tasks.parquet").unlink()
    with pytest.raises(FileNotFoundError, match=r"has no meta/tasks\.parquet: the dataset is incomplete"):
        LeRobotDataset(ds)


def test_a_corrupt_png_is_named(made, tmp_path):
    ds = _copy(made.img, tmp_path)
    cam = "observation.images.base"

    def edit(c):
        rows = c[cam].to_pylist()
        rows[3] = {"bytes": b"not a png", "path": None}
        return {**c, cam: pa.array(rows, c[cam].type)}

    _edit_table(ds.joinpath(*DATA), edit)
    with pytest.raises(ValueError, match=r"episode 0, column observation\.images\.base, row 3: the image cannot be decoded"):  # fmt: skip
        convert(ds, tmp_path / "out", progress=False)


def test_a_corrupt_video_frame_is_named(made, tmp_path):
    """400 bytes of a frame overwritten (a third into the mp4's media data, before its index at the end): PyAV's
    error names neither the file nor the episode; the reader's names both and the fix."""
    ds = _copy(made.vid, tmp_path)
    video = ds.joinpath(*VIDEO)
    raw = bytearray(video.read_bytes())
    mdat, moov = raw.find(b"mdat"), raw.find(b"moov")
    assert 0 < mdat < moov  # PyAV writes the frames first, the index last
    at = mdat + (moov - mdat) // 3
    raw[at : at + 400] = b"\xff" * 400
    video.write_bytes(bytes(raw))
    with pytest.raises(
        ValueError, match=r"file-000\.mp4 cannot be decoded .* episode \d: the video is corrupt"
    ):
        convert(ds, tmp_path / "out", val_episodes=0, progress=False)


def test_vqa_stride_zero_is_refused(made, tmp_path, capsys):
    from motvla.cli import main

    with pytest.raises(ValueError, match=r"--vqa_stride must be an integer >= 1"):
        convert(made.img, tmp_path / "out", vqa_stride=0, progress=False)
    assert not (tmp_path / "out").exists()  # refused before anything was written
    with pytest.raises(SystemExit) as e:  # the command: one line, no traceback
        main(
            [
                "data",
                "lerobot",
                "--repo_dir",
                str(made.img),
                "--out",
                str(tmp_path / "out"),
                "--vqa_stride",
                "0",
            ]
        )
    assert e.value.code == 2 and "--vqa_stride must be" in capsys.readouterr().err


def test_the_command_names_a_bad_timestamp_in_one_line(made, tmp_path, capsys):
    from motvla.cli import main

    ds = _copy(made.img, tmp_path)
    _edit_table(ds.joinpath(*DATA), lambda c: {**c, "timestamp": pa.array(c["timestamp"].to_numpy() * 0.5)})
    with pytest.raises(SystemExit) as e:
        main(["data", "lerobot", "--repo_dir", str(ds), "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err
    assert e.value.code == 2 and "row" in err and "timestamp" in err and "Traceback" not in err


# ---------------------------------------------------------------------- output directories


def test_conversion_is_rebuilt_after_an_in_place_edit(made, tmp_path):
    """The shards record the dataset's stamp: an in-place edit rebuilds them (they used to be kept), an unchanged
    dataset keeps them untouched."""
    ds = _copy(made.img, tmp_path)
    out = tmp_path / "out"
    first = convert(ds, out, val_episodes=0, progress=False)
    _edit_table(ds.joinpath(*DATA), lambda c: {**c, "action": pa.array([[9.0] * 4] * len(c["action"]), pa.list_(pa.float32(), 4))})  # fmt: skip
    again = convert(ds, out, val_episodes=0, progress=False)
    assert all((ep.actions == 9.0).all() for ep in read_episodes(out / "episodes" / "train"))
    assert first["output"].startswith("new directory")
    assert "replaced the earlier output whole (the dataset changed since: data/chunk-000/file-000.parquet" in again["output"]  # fmt: skip
    shards = {p: p.stat().st_mtime_ns for p in (out / "episodes" / "train").iterdir()}
    kept = convert(ds, out, val_episodes=0, progress=False)
    assert kept["output"].startswith("up to date") and kept["train"] == 4
    assert {p: p.stat().st_mtime_ns for p in (out / "episodes" / "train").iterdir()} == shards


def test_conversion_with_other_settings_leaves_nothing_of_the_earlier_one(made, tmp_path):
    """A validation split (and its robot VQA) made by the first run is gone after a run without one."""
    out = tmp_path / "out"
    convert(made.img, out, val_episodes=1, progress=False)
    assert (out / "episodes" / "val").is_dir() and (out / "vqa" / "val").is_dir()
    summary = convert(made.img, out, val_episodes=0, progress=False)
    assert os.listdir(out / "episodes") == ["train"] and os.listdir(out / "vqa") == ["train"]
    assert sorted(os.listdir(out)) == ["episodes", "lerobot_source.json", "vqa"]
    assert summary["output"].startswith("replaced the earlier output whole (other settings)")
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".out.tmp")]  # no build left beside it


@pytest.mark.parametrize("where", ["foreign", "same", "inside"])
def test_conversion_refuses_a_foreign_or_overlapping_out(made, tmp_path, where):
    ds = _copy(made.img, tmp_path)
    out = {"foreign": tmp_path / "mine", "same": ds, "inside": ds / "converted"}[where]
    if where == "foreign":
        out.mkdir()
        (out / "notes.txt").write_text("keep me")
    before = _files(ds)
    match = r"is not empty and is not an earlier output of motvla data lerobot \(it holds notes\.txt\)" if where == "foreign" else rf"--out .* {'is' if where == 'same' else 'is inside'} the input dataset"  # fmt: skip
    with pytest.raises(ValueError, match=match):
        convert(ds, out, progress=False)
    assert _files(ds) == before
    if where == "foreign":
        assert os.listdir(out) == ["notes.txt"]


def test_to_lerobot_replaces_its_earlier_export_whole(made, tmp_path, capsys):
    """A 2-episode PNG export over a 4-episode video export: no video, episode or data file of the first is left
    (reading back used to find the old video beside the new parquet)."""
    from motvla.cli import main

    out = _copy(made.vid, tmp_path, "lr")
    two = tmp_path / "two"
    write_shards(two, ramp_episode, 2, fmt=EPISODE_FORMAT, prefix="demo", samples_per_shard=2, progress=False)
    main(["data", "to-lerobot", "--shards", str(two), "--out", str(out), "--video", "false"])
    assert not (out / "videos").exists() and sorted(os.listdir(out)) == ["data", "meta"]
    ds = LeRobotDataset(out)
    assert len(ds) == 2
    for i in range(2):
        np.testing.assert_array_equal(ds.episode(i).images["observation.images.base"], ramp_episode(i).rgb)
    assert "replaced the earlier export whole" in capsys.readouterr().out


def test_to_lerobot_refuses_a_foreign_directory(made, tmp_path):
    out = tmp_path / "lr"
    out.mkdir()
    (out / "notes.txt").write_text("keep me")
    with pytest.raises(ValueError, match=r"not empty and is not an earlier output of motvla data to-lerobot"):
        export(made.demos, out, video=False, progress=False)
    assert os.listdir(out) == ["notes.txt"]


@pytest.mark.parametrize("where", ["same", "inside"])
def test_to_lerobot_refuses_out_in_its_input(made, tmp_path, where):
    demos = _copy(made.demos, tmp_path, "demos")
    before = _files(demos)
    out = demos if where == "same" else demos / "lr"
    with pytest.raises(ValueError, match=rf"--out .* {'is' if where == 'same' else 'is inside'} the input episode shard set"):  # fmt: skip
        export(demos, out, video=False, progress=False)
    assert _files(demos) == before


def test_a_failed_rebuild_leaves_the_earlier_output(made, tmp_path):
    """The rebuild goes to a directory beside ``out`` and takes its place only when complete: a dataset broken
    between two runs leaves the first run's shards as they were, and no build beside them."""
    ds = _copy(made.img, tmp_path)
    out = tmp_path / "out"
    convert(ds, out, val_episodes=0, progress=False)
    before = {p: p.read_bytes() for p in out.rglob("*") if p.is_file()}
    _edit_table(ds.joinpath(*DATA), lambda c: {**c, "timestamp": pa.array(c["timestamp"].to_numpy() * 0.5)})
    with pytest.raises(ValueError, match=r"timestamp"):
        convert(ds, out, val_episodes=0, progress=False)
    assert {p: p.read_bytes() for p in out.rglob("*") if p.is_file()} == before
    assert sorted(os.listdir(tmp_path)) == ["ds", "out"]


def test_out_holding_the_current_directory_is_refused(made, tmp_path, monkeypatch):
    out = _copy(made.img, tmp_path, "lr")  # an earlier export, which would be replaced
    monkeypatch.chdir(out / "meta")
    with pytest.raises(ValueError, match=r"is or contains the current directory"):
        export(made.demos, out, video=False, progress=False)
    assert (out / "meta" / "info.json").is_file()
