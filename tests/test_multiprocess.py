"""Multi-process behaviour on CPU beside the strategies (2 processes over gloo): DDP ranks and loader workers
splitting the shards, validation on 2 processes with one held-out shard (#14), a wedged collective, the launchers
(torchrun, the SLURM script) and a locked checkpoint directory (the strategies: tests/test_distributed.py)."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
import yaml

from helpers.artifacts import write_episodes
from helpers.multi_process import HELPERS_DIR, fit_on_2, procedural_stage1_yaml
from helpers.stages import ROOT, stage1_yaml, stage2_yaml
from motvla.data import write_shards
from motvla.data.formats import VQA_FORMAT
from motvla.data.procedural import procedural_sample


@pytest.mark.distributed
def test_ddp_ranks_and_workers_split_the_shards(tmp_path):
    write_shards(
        tmp_path / "shards",
        lambda i: procedural_sample(i, image_size=32),
        48,
        fmt=VQA_FORMAT,
        samples_per_shard=6,
        progress=False,
    )
    out = tmp_path / "out"
    out.mkdir()
    r = subprocess.run(
        [sys.executable, str(HELPERS_DIR / "ddp_read_keys.py"), str(tmp_path / "shards"), str(out)],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert r.returncode == 0, r.stderr[-3000:]
    a = json.loads((out / "rank0.json").read_text())
    b = json.loads((out / "rank1.json").read_text())
    assert len(a) == len(set(a)) == 24 and len(b) == len(set(b)) == 24
    assert not set(a) & set(b)
    assert len(set(a) | set(b)) == 48


# ------------------------------------------------------------------------ #14: validation on 2 processes


def _ddp_fit(config: Path, root: Path, *extra: str) -> subprocess.CompletedProcess:
    """``motvla fit`` on 2 CPU processes (gloo), as the README's multi-device recipe runs it."""
    argv = [sys.executable, "-m", "motvla.cli", "fit", "--config", str(config)]
    argv += ["--trainer.accelerator=cpu", "--trainer.devices=2", "--trainer.strategy=ddp"]
    argv += ["--trainer.limit_val_batches=null", *extra]
    env = {**os.environ, "MOTVLA_COLLECTIVE_TIMEOUT": "120"}
    # 5 minutes: two processes each start torch, build the debug model and run a few steps (about a minute);
    # the hang this guards against lasted until killed
    return subprocess.run(argv, capture_output=True, text=True, timeout=300, cwd=root, env=env)


@pytest.mark.distributed
def test_stage1_trains_and_validates_on_2_processes_with_one_val_shard(tmp_path):
    """One validation shard of 13 samples, 2 processes x 2 loader workers: shards split per process would leave
    one rank without a batch (the hang of #14); the held-out share gives every rank the same batches."""
    data = tmp_path / "shapes"
    for split, n in (("train", 64), ("val", 13)):
        write_shards(data / split, lambda i, s=split: procedural_sample(i, split=s, image_size=32), n,
                     fmt=VQA_FORMAT, samples_per_shard=64, progress=False)  # fmt: skip
    cfg = stage1_yaml(tmp_path, data, 4)
    c = yaml.safe_load(cfg.read_text())
    c["data"]["init_args"].update(num_workers=2, val_batch_size=4, samples_per_epoch=16)
    cfg.write_text(yaml.safe_dump(c))
    r = _ddp_fit(cfg, tmp_path)
    assert r.returncode == 0, r.stderr[-4000:]
    ck = torch.load(tmp_path / "ckpt" / "last.ckpt", weights_only=True)
    assert ck["global_step"] == 4
    metrics = (next(tmp_path.rglob("metrics.csv"))).read_text()
    assert "val/loss" in metrics and "val/shapes/token_acc" in metrics


@pytest.mark.distributed
def test_stage2_trains_and_validates_on_2_processes_with_one_val_shard(stage1, tmp_path):
    data = tmp_path / "episodes"
    write_episodes(data / "train", 4)
    write_episodes(data / "val", 1, start=100, T=13)  # one shard, 13 windows over 2 ranks
    r = _ddp_fit(stage2_yaml(tmp_path, data, stage1, 4), tmp_path)
    assert r.returncode == 0, r.stderr[-4000:]
    ck = torch.load(tmp_path / "ckpt" / "last.ckpt", weights_only=True)
    assert ck["global_step"] == 4
    assert "val/action_mse" in (next(tmp_path.rglob("metrics.csv"))).read_text()


@pytest.mark.distributed
def test_a_wedged_collective_ends_with_a_message_instead_of_hanging():
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = str(s.getsockname()[1])
    r = subprocess.run(
        [sys.executable, str(HELPERS_DIR / "wedged_collective.py"), port],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert "rank1 exit 3" in r.stdout, r.stdout + r.stderr[-3000:]
    assert "rank 1/2: a test gather did not complete within 3 s" in r.stderr


# ------------------------------------------------------------------------ #15: launchers


@pytest.mark.distributed
def test_torchrun_launches_a_stage_as_lightning_does(tmp_path):
    """`torchrun --nproc-per-node 2 -m motvla.cli fit ...`: Lightning takes the ranks from torchrun's environment
    (no second launch of its own) and the run trains both ranks to the last step."""
    import socket

    cfg = procedural_stage1_yaml(tmp_path, 2)
    with socket.socket() as s:  # torchrun's rendezvous port (its "0" is not a free port for both ranks)
        s.bind(("127.0.0.1", 0))
        port = str(s.getsockname()[1])
    argv = [sys.executable, "-m", "torch.distributed.run", "--nproc-per-node", "2", "--master-port", port,
            "-m", "motvla.cli", "fit", "--config", str(cfg), f"--config={ROOT / 'configs/strategy/ddp.yaml'}",
            "--trainer.accelerator=cpu", "--trainer.devices=2"]  # fmt: skip
    env = {**os.environ, "MOTVLA_COLLECTIVE_TIMEOUT": "120"}
    r = subprocess.run(argv, capture_output=True, text=True, timeout=300, cwd=tmp_path, env=env)
    assert r.returncode == 0, r.stderr[-4000:]
    assert torch.load(tmp_path / "ckpt" / "last.ckpt", weights_only=True)["global_step"] == 2


def test_the_slurm_script_passes_its_job_to_motvla_fit(tmp_path):
    """scripts/slurm_fit.sbatch run as SLURM would run it (its environment, `srun` on PATH): the `motvla fit`
    it starts parses, with the job's nodes, GPUs per node and W&B group, and a requeued job resumes."""
    bindir = tmp_path / "bin"
    bindir.mkdir()
    # srun: drop its own options, run the command with --print_config (the configuration the ranks would train)
    (bindir / "srun").write_text(
        '#!/bin/bash\nwhile [[ "$1" == --* ]]; do shift; done\nexec "$@" --print_config\n'
    )
    (bindir / "srun").chmod(0o755)
    (bindir / "python").write_text(f'#!/bin/bash\nexec {sys.executable} "$@"\n')  # this venv's
    (bindir / "python").chmod(0o755)
    env = {**os.environ, "PATH": f"{bindir}:{os.environ['PATH']}", "SLURM_JOB_NUM_NODES": "2",
           "SLURM_GPUS_ON_NODE": "8", "SLURM_JOB_ID": "4242", "SLURM_RESTART_COUNT": "1"}  # fmt: skip
    r = subprocess.run(["bash", str(ROOT / "scripts" / "slurm_fit.sbatch"), "stages/de_sft.yaml",
                        "--config", "configs/strategy/fsdp2.yaml"],
                       capture_output=True, text=True, timeout=120, cwd=ROOT, env=env)  # fmt: skip
    assert r.returncode == 0, r.stderr[-3000:]
    cfg = yaml.safe_load(r.stdout[r.stdout.index("seed_everything") :])
    assert cfg["trainer"]["num_nodes"] == 2 and str(cfg["trainer"]["devices"]) == "8"
    assert cfg["trainer"]["strategy"]["class_path"] == "motvla.train.strategies.FSDP2Strategy"
    assert cfg["trainer"]["logger"]["init_args"]["group"] == "slurm-4242"
    assert cfg["ckpt_path"] == "last"


@pytest.mark.distributed
@pytest.mark.parametrize("strategy", ("ddp", "fsdp2"))
def test_a_locked_checkpoint_directory_stops_every_rank(strategy, tmp_path):
    """Another run holds the checkpoint directory: rank 0 is refused the lock and broadcasts it, so both ranks of
    a 2-process `motvla fit` stop at set-up with the message (exit 2) instead of rank 1 waiting at a barrier."""
    from motvla.core.files import OutputLock

    cfg = procedural_stage1_yaml(tmp_path, 2)
    ckpt = tmp_path / "ckpt"
    with OutputLock(ckpt, what="another motvla fit"):
        r = fit_on_2(cfg, strategy, tmp_path)
    assert r.returncode == 2, r.stderr[-4000:]
    assert "another motvla fit" in r.stderr and "motvla fit: error:" in r.stderr
    assert not list(ckpt.glob("*.ckpt"))  # nothing was written into the other run's directory
