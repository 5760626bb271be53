"""One writer per output directory (#14 item 6): the lock, stale locks, and temporary files of killed writers.

The other writers here are real processes (``python -c``), as they are in use: two ``motvla data`` commands
started into one directory, or a run killed with SIGKILL.
"""

from __future__ import annotations

import json
import logging
import os
import signal
import socket
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest
import webdataset as wds

from helpers.episodes import small_episode
from motvla.core.files import LOCK_NAME, TEMP_RE, OutputLock, OutputLockedError, remove_temp_files, temp_path
from motvla.data.formats import VQA_FORMAT, VQASample
from motvla.data.shards import load_manifest, update_manifest, write_shards

HOLDER = r"""
import sys
from motvla.core.files import OutputLock
lock = OutputLock(sys.argv[1], what="holder of the test", clean=False)
lock.acquire()
print("locked", flush=True)
if sys.argv[2] == "exit":  # die holding it: the lock file stays behind with a dead pid
    import os
    os._exit(0)
sys.stdin.read()  # hold it until the test closes stdin
lock.release()
"""

WRITER = r"""
import dataclasses, os, signal, sys, time
from motvla.data.formats import VQA_FORMAT
from motvla.data.procedural import procedural_sample
from motvla.data.shards import write_shards
from motvla.core.files import OutputLockedError

out, tag, n, kill_at, delay, go = sys.argv[1], sys.argv[2], int(sys.argv[3]), int(sys.argv[4]), float(sys.argv[5]), sys.argv[6]

def make(i):
    if i == kill_at:
        os.kill(os.getpid(), signal.SIGKILL)  # killed mid-shard, like an OOM kill or a preempted job
    time.sleep(delay)
    return dataclasses.replace(procedural_sample(i, seed=int(tag), image_size=16), source=f"writer-{tag}")

print("ready", flush=True)
while go != "-" and not os.path.exists(go):
    time.sleep(0.002)
try:
    m = write_shards(out, make, n, fmt=VQA_FORMAT, prefix="p", samples_per_shard=4, extra={"tag": tag},
                     progress=False)
except OutputLockedError as e:
    print("LOCKED", " ".join(str(e).split()), flush=True)
    sys.exit(3)
print("OK", m["num_samples"], flush=True)
"""


def _holder(directory: Path, mode: str = "hold") -> subprocess.Popen:
    p = subprocess.Popen(
        [sys.executable, "-c", HOLDER, str(directory), mode],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
    )
    assert p.stdout.readline().strip() == "locked"
    return p


def _release(p: subprocess.Popen) -> None:
    p.stdin.close()
    assert p.wait(timeout=10) == 0


def _writer(
    out: Path, tag: int, n: int, kill_at: int = -1, delay: float = 0.0, go: str = "-"
) -> subprocess.Popen:
    p = subprocess.Popen(
        [sys.executable, "-c", WRITER, str(out), str(tag), str(n), str(kill_at), str(delay), go],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    assert p.stdout.readline().strip() == "ready"
    return p


def _expected(i: int, tag: int = 0) -> VQASample:
    from motvla.data.procedural import procedural_sample

    return procedural_sample(i, seed=tag, image_size=16)


def _read_back(directory: Path) -> list[VQASample]:
    urls = [str(directory / s["name"]) for s in load_manifest(directory)["shards"]]
    return [
        VQASample.from_wds(raw)
        for raw in wds.DataPipeline(wds.SimpleShardList(urls), wds.tarfile_to_samples())
    ]


def _assert_set_of(directory: Path, tag: int, n: int) -> None:
    """``directory`` holds exactly samples 0..n-1 of writer ``tag``, and no temporary file."""
    m = load_manifest(directory)
    assert m["tag"] == str(tag) and m["num_samples"] == n
    back = _read_back(directory)
    assert len(back) == n
    for i, s in enumerate(back):
        want = _expected(i, tag)
        assert s.source == f"writer-{tag}", (i, s.source)
        assert (s.prompt, s.answer) == (want.prompt, want.answer), i
        assert np.array_equal(s.images[0], want.images[0]), i
    assert [f for f in os.listdir(directory) if TEMP_RE.match(f) or f == LOCK_NAME] == []


def test_a_second_writer_is_refused_naming_the_owner(tmp_path):
    holder = _holder(tmp_path)
    try:
        with pytest.raises(OutputLockedError) as e:
            OutputLock(tmp_path, what="second").acquire()
        msg = str(e.value)
        assert f"pid {holder.pid} on host {socket.gethostname()!r}" in msg
        assert "'holder of the test'" in msg and "started 20" in msg
        assert "Wait for it to finish, or write to another directory" in msg
        assert str(tmp_path) in msg
        # write_shards goes through the lock, and writes nothing while refused
        with pytest.raises(OutputLockedError, match=f"pid {holder.pid} "):
            write_shards(tmp_path, _expected, 4, fmt=VQA_FORMAT, progress=False)
        assert sorted(os.listdir(tmp_path)) == [LOCK_NAME]
        # the owner's lock survived the refused attempts
        assert json.loads((tmp_path / LOCK_NAME).read_text())["pid"] == holder.pid
    finally:
        _release(holder)
    assert not (tmp_path / LOCK_NAME).exists()  # the owner released it
    write_shards(tmp_path, _expected, 4, fmt=VQA_FORMAT, progress=False)  # now free
    assert not (tmp_path / LOCK_NAME).exists()


def test_update_manifest_is_refused_while_a_writer_holds_the_set(tmp_path):
    write_shards(tmp_path, _expected, 4, fmt=VQA_FORMAT, progress=False)
    before = (tmp_path / "manifest.json").read_text()
    holder = _holder(tmp_path)
    try:
        with pytest.raises(OutputLockedError, match=f"pid {holder.pid} "):
            update_manifest(tmp_path, stats={"x": 1})
        assert (tmp_path / "manifest.json").read_text() == before
    finally:
        _release(holder)
    assert update_manifest(tmp_path, stats={"x": 1})["stats"] == {"x": 1}


def test_a_stale_lock_of_an_exited_process_is_taken_over(tmp_path, caplog):
    dead = _holder(tmp_path, mode="exit")
    assert dead.wait(timeout=10) == 0
    assert json.loads((tmp_path / LOCK_NAME).read_text())["pid"] == dead.pid  # left behind
    with caplog.at_level(logging.WARNING, logger="motvla.core.files"):
        m = write_shards(tmp_path, _expected, 4, fmt=VQA_FORMAT, progress=False)
    assert m["num_samples"] == 4
    assert f"the owner (pid {dead.pid}) has exited" in caplog.text and "stale lock" in caplog.text
    assert not (tmp_path / LOCK_NAME).exists()


def test_a_lock_from_another_host_is_never_taken_over(tmp_path):
    dead = subprocess.run(
        [sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True
    )
    record = {"pid": int(dead.stdout), "host": "some-other-host", "what": "x", "command": "motvla data x"}
    (tmp_path / LOCK_NAME).write_text(json.dumps(record))
    with pytest.raises(OutputLockedError) as e:
        OutputLock(tmp_path, what="second").acquire()
    msg = " ".join(str(e.value).split())
    assert "on host 'some-other-host'" in msg and "never cleared automatically" in msg
    assert f"if that process is no longer running, remove {tmp_path / LOCK_NAME} by hand" in msg
    assert json.loads((tmp_path / LOCK_NAME).read_text()) == record


def test_a_killed_writers_leftovers_are_removed_and_the_rerun_completes_the_set(tmp_path):
    out = tmp_path / "set"
    killed = _writer(out, tag=7, n=12, kill_at=6)  # dies in shard 1, after shard 0 is complete
    killed.communicate(timeout=30)
    assert killed.returncode == -signal.SIGKILL
    left = sorted(os.listdir(out))
    assert LOCK_NAME in left and "p-000000.tar" in left and "manifest.json" not in left
    assert [f for f in left if f.startswith(".p-000001.tar.tmp-")], left  # its half shard
    (out / "p-000002.tar.tmp").write_bytes(b"half")  # the fixed names of an older motvla
    (out / "manifest.json.tmp").write_text("{")
    rerun = _writer(out, tag=7, n=12)
    _, err = rerun.communicate(timeout=30)
    assert rerun.returncode == 0, err
    err = " ".join(err.split())
    assert f"the owner (pid {killed.pid}) has exited: taking over the stale lock" in err
    assert "removed 3 temporary file(s)" in err and "p-000002.tar.tmp" in err and "manifest.json.tmp" in err
    _assert_set_of(out, tag=7, n=12)


def test_leftover_temp_files_are_logged_and_a_live_writers_are_kept(tmp_path, caplog):
    dead = subprocess.run(
        [sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True
    )
    live = _holder(tmp_path / "elsewhere")
    try:
        (tmp_path / f".a.tar.tmp-{int(dead.stdout)}-0badcafe").write_bytes(b"x")
        (tmp_path / f".last.ckpt.tmp-{int(dead.stdout)}").write_bytes(b"x")  # the older checkpoint name
        (tmp_path / "b.tar.tmp").write_bytes(b"x")
        (tmp_path / f".c.tar.tmp-{live.pid}-12345678").write_bytes(b"x")  # a live writer's
        (tmp_path / "keep.tar").write_bytes(b"x")
        with caplog.at_level(logging.WARNING, logger="motvla.core.files"):
            removed = remove_temp_files(tmp_path, "test")
        assert sorted(p.name for p in removed) == sorted(
            [f".a.tar.tmp-{int(dead.stdout)}-0badcafe", f".last.ckpt.tmp-{int(dead.stdout)}", "b.tar.tmp"]
        )
        assert sorted(os.listdir(tmp_path)) == sorted(
            [f".c.tar.tmp-{live.pid}-12345678", "elsewhere", "keep.tar"]
        )
        assert "removed 3 temporary file(s)" in caplog.text and "b.tar.tmp" in caplog.text
    finally:
        _release(live)


def test_two_concurrent_writers_exactly_one_succeeds_and_the_shards_are_the_winners(tmp_path):
    out, go = tmp_path / "set", tmp_path / "go"
    a = _writer(out, tag=1, n=16, delay=0.03, go=str(go))
    b = _writer(out, tag=2, n=16, delay=0.03, go=str(go))
    go.touch()  # both start at once; a write takes ~0.5 s, far longer than the start skew
    outs = {}
    for tag, p in ((1, a), (2, b)):
        stdout, _ = p.communicate(timeout=30)
        outs[tag] = (p.returncode, stdout)
    winners = [t for t, (rc, _) in outs.items() if rc == 0]
    losers = [t for t, (rc, _) in outs.items() if rc == 3]
    assert len(winners) == 1 and len(losers) == 1, outs
    (winner,), (loser,) = winners, losers
    assert outs[winner][1].strip() == "OK 16"
    winner_pid = (a if winner == 1 else b).pid
    assert outs[loser][1].startswith("LOCKED") and f"pid {winner_pid} " in outs[loser][1]
    _assert_set_of(out, tag=winner, n=16)


def test_temp_names_are_unique_per_writer(tmp_path):
    names = {temp_path(tmp_path / "shard-000000.tar").name for _ in range(100)}
    assert len(names) == 100
    for n in names:
        m = TEMP_RE.match(n)
        assert m is not None and n.startswith(".shard-000000.tar.tmp-") and int(m.group("pid")) == os.getpid()


def test_nesting_in_one_thread_is_allowed_and_another_thread_is_refused(tmp_path):
    with OutputLock(tmp_path, what="outer"):
        with OutputLock(tmp_path / ".", what="inner"):  # another spelling of the same directory
            pass
        assert (tmp_path / LOCK_NAME).exists()  # the inner release left the outer lock in place
        errors: list[BaseException] = []

        def other() -> None:
            try:
                OutputLock(tmp_path, what="thread").acquire()
            except BaseException as e:
                errors.append(e)

        t = threading.Thread(target=other)
        t.start()
        t.join()
        assert len(errors) == 1 and isinstance(errors[0], OutputLockedError)
        assert "another thread of this process" in str(errors[0])
    assert not (tmp_path / LOCK_NAME).exists()


def test_a_lock_is_only_removed_if_it_is_still_ours(tmp_path, caplog):
    lock = OutputLock(tmp_path, what="mine")
    lock.acquire()
    other = {"pid": 1, "host": socket.gethostname(), "what": "someone else", "token": "x"}
    (tmp_path / LOCK_NAME).write_text(json.dumps(other))  # replaced by hand while we held it
    with caplog.at_level(logging.WARNING, logger="motvla.core.files"):
        lock.release()
    assert json.loads((tmp_path / LOCK_NAME).read_text()) == other
    assert "no longer this process's" in caplog.text


def test_checkpoint_io_uses_unique_temp_names_and_cleans_dead_writers_temps(tmp_path, monkeypatch):
    import torch

    from motvla.train.checkpointing import AtomicCheckpointIO

    dead = subprocess.run(
        [sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True
    )
    ckpt = tmp_path / "checkpoints"
    ckpt.mkdir()
    (ckpt / f".last.ckpt.tmp-{int(dead.stdout)}").write_bytes(b"truncated")
    live = _holder(tmp_path / "elsewhere")
    try:
        (ckpt / f".step000250.ckpt.tmp-{live.pid}-abcdef01").write_bytes(b"in progress")
        seen = []
        io = AtomicCheckpointIO()
        real_save = torch.save
        monkeypatch.setattr(torch, "save", lambda obj, f: (seen.append(Path(f).name), real_save(obj, f)))
        io.save_checkpoint({"x": torch.ones(2)}, ckpt / "last.ckpt")
        io.save_checkpoint({"x": torch.zeros(2)}, ckpt / "last.ckpt")
        monkeypatch.undo()
        assert len(set(seen)) == 2 and all(TEMP_RE.match(n) for n in seen)  # a fresh name per save
        assert sorted(os.listdir(ckpt)) == sorted(["last.ckpt", f".step000250.ckpt.tmp-{live.pid}-abcdef01"])
        assert torch.equal(io.load_checkpoint(ckpt / "last.ckpt")["x"], torch.zeros(2))
    finally:
        _release(live)


def test_training_holds_its_checkpoint_directory(tmp_path):
    import lightning as L
    from lightning.pytorch.callbacks import Callback, ModelCheckpoint
    from lightning.pytorch.demos.boring_classes import BoringModel

    from motvla.train.callbacks.output_lock import OutputDirLock

    ckpt = tmp_path / "checkpoints"

    def trainer(*extra: Callback) -> L.Trainer:
        return L.Trainer(
            accelerator="cpu",
            max_steps=2,
            logger=False,
            enable_progress_bar=False,
            enable_model_summary=False,
            default_root_dir=tmp_path,
            callbacks=[ModelCheckpoint(dirpath=ckpt, save_last=True), OutputDirLock(), *extra],
        )

    seen = []

    class Watch(Callback):
        def on_train_batch_end(self, *a, **k) -> None:
            seen.append(json.loads((ckpt / LOCK_NAME).read_text())["pid"])

    trainer(Watch()).fit(BoringModel())
    assert seen == [os.getpid(), os.getpid()]  # held while training
    assert (ckpt / "last.ckpt").is_file() and not (ckpt / LOCK_NAME).exists()  # released after fit

    holder = _holder(ckpt)
    try:
        with pytest.raises(OutputLockedError, match=f"pid {holder.pid} "):
            trainer().fit(BoringModel())
    finally:
        _release(holder)

    class Fail(Callback):
        def on_train_batch_end(self, *a, **k) -> None:
            raise RuntimeError("boom")

    with pytest.raises(RuntimeError, match="boom"):
        trainer(Fail()).fit(BoringModel())
    assert not (ckpt / LOCK_NAME).exists()  # a failed run releases it too


def _episodes(path: Path) -> None:
    """3 episodes of 4 frames (the small episodes of tests/test_nonfinite.py)."""
    from motvla.data.formats import EPISODE_FORMAT

    write_shards(
        path, lambda i: small_episode(i, T=4), 3, fmt=EPISODE_FORMAT, samples_per_shard=2, progress=False
    )


def test_stats_are_refused_while_a_writer_holds_the_set(tmp_path):
    from motvla.data.stats import compute_episode_stats

    _episodes(tmp_path)
    holder = _holder(tmp_path)
    try:
        with pytest.raises(OutputLockedError, match=f"pid {holder.pid} "):
            compute_episode_stats(tmp_path, progress=False)
        assert "stats" not in load_manifest(tmp_path)
    finally:
        _release(holder)
    assert compute_episode_stats(tmp_path, progress=False)["num_episodes"] == 3
    assert load_manifest(tmp_path)["stats"]["num_frames"] == 12 and not (tmp_path / LOCK_NAME).exists()


def test_stats_of_a_missing_directory_do_not_create_it(tmp_path):
    from motvla.data.stats import compute_episode_stats

    with pytest.raises(FileNotFoundError):
        compute_episode_stats(tmp_path / "nope", progress=False)
    with pytest.raises(FileNotFoundError):
        OutputLock(tmp_path / "nope", what="x", create=False).acquire()
    assert not (tmp_path / "nope").exists()


def test_a_second_evaluation_into_a_held_directory_is_refused_before_it_writes(tmp_path, capsys):
    from motvla.cli import main

    out = tmp_path / "eval"
    out.mkdir()
    (out / "config.yaml").write_text("the first evaluation's\n")
    holder = _holder(out)
    try:
        with pytest.raises(SystemExit) as e:
            main(["evaluate", str(tmp_path / "any.ckpt"), "--out", str(out)])
        assert e.value.code == 2 and f"pid {holder.pid} " in capsys.readouterr().err
        assert (out / "config.yaml").read_text() == "the first evaluation's\n"
    finally:
        _release(holder)
