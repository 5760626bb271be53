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
from helpers.multi_process import (
    HELPERS_DIR,
    fit_on_2,
    procedural_stage1_yaml,
    reported_yaml,
    reports,
    strategy_run,
)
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


def _free_port() -> str:
    """A free port for a rendezvous (torchrun's "0" is not one port for every rank)."""
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return str(s.getsockname()[1])


def _launched(procs: list, logs: list[Path]) -> None:
    """Waits for every process (its output in its log file: pipes read one by one could fill and stall the
    other), asserting each ended well."""
    for p, log in zip(procs, logs, strict=True):
        assert p.wait(timeout=300) == 0, log.read_text()[-4000:]


# srun as SLURM runs a job step: SLURM_NTASKS tasks, SLURM_NTASKS_PER_NODE on each node, each with its ranks in
# SLURM_PROCID / SLURM_NODEID / SLURM_LOCALID (the "nodes" here are one machine, as their shared filesystem is)
_FAKE_SRUN = """#!/bin/bash
while [[ "$1" == --* ]]; do shift; done
pids=()
for ((t = 0; t < SLURM_NTASKS; t++)); do
  SLURM_PROCID=$t SLURM_NODEID=$((t / SLURM_NTASKS_PER_NODE)) SLURM_LOCALID=$((t % SLURM_NTASKS_PER_NODE)) "$@" &
  pids+=($!)
done
rc=0
for p in "${pids[@]}"; do wait "$p" || rc=$?; done
exit $rc
"""


def _sbatch(run: Path, cfg: Path, nodes: int, tasks_per_node: int, *extra: str, restart: int = 0) -> None:
    """scripts/slurm_fit.sbatch in ``run`` as SLURM runs a job of ``nodes`` x ``tasks_per_node`` (its environment,
    the fake srun above on PATH), training ``cfg`` on CPU under DDP."""
    bindir = run / "bin"
    bindir.mkdir(exist_ok=True)
    (bindir / "srun").write_text(_FAKE_SRUN)
    (bindir / "python").write_text(f'#!/bin/bash\nexec {sys.executable} "$@"\n')  # this venv's
    for f in ("srun", "python"):
        (bindir / f).chmod(0o755)
    n = nodes * tasks_per_node
    env = {**os.environ, "PATH": f"{bindir}:{os.environ['PATH']}", "PYTHONPATH": str(HELPERS_DIR),
           "SLURM_JOB_ID": "4242", "SLURM_JOB_NAME": "motvla", "SLURM_JOB_NUM_NODES": str(nodes),
           "SLURM_NNODES": str(nodes), "SLURM_NTASKS": str(n), "SLURM_NTASKS_PER_NODE": str(tasks_per_node),
           "SLURM_NODELIST": "127.0.0.1", "SLURM_RESTART_COUNT": str(restart), "MASTER_PORT": _free_port(),
           "MOTVLA_COLLECTIVE_TIMEOUT": "120", "WANDB_MODE": "offline", "WANDB_SILENT": "true"}  # fmt: skip
    argv = ["bash", str(ROOT / "scripts" / "slurm_fit.sbatch"), str(cfg),
            f"--config={ROOT / 'configs/strategy/ddp.yaml'}", "--trainer.accelerator=cpu", *extra]  # fmt: skip
    log = run / f"sbatch-{nodes}x{tasks_per_node}.log"
    with log.open("w") as out:
        _launched([subprocess.Popen(argv, stdout=out, stderr=subprocess.STDOUT, cwd=run, env=env)], [log])


def _as_one_node_of_two(run: Path, base: list[dict], launcher: str) -> list[dict]:
    """The ranks of a 2-node run read the samples one node of 2 processes reads (shards split by global rank and
    loader worker: each rank its own) and train to its losses; returns the run's reports."""
    got = reports(run)
    for g, w in zip(got, base, strict=True):
        assert g["world_size"] == 2 and g["global_step"] == 2, (launcher, g)
        assert g["batches"] == w["batches"], launcher
        # measured: equal bit for bit (the same 2 ranks and the same gloo all-reduce, however they are placed)
        assert g["losses"] == w["losses"], (launcher, g["losses"], w["losses"])
    assert not set(got[0]["batches"]) & set(got[1]["batches"])  # each rank its own samples
    return got


@pytest.mark.distributed
def test_two_nodes_on_the_loopback_train_as_one_node_of_two_and_resume_on_one(tmp_path):
    """Stage 1 as 2 nodes x 1 process over the loopback, launched by torchrun on each "node" (``--nnodes 2
    --node-rank 0|1``) and by scripts/slurm_fit.sbatch through a fake srun (``--trainer.num_nodes 2`` from the job's
    node count): the same samples per rank and the same losses as 1 node x 2 processes, 2 steps each, and the
    2-node checkpoint resumes as a job requeued on 1 node of 2 tasks (``--ckpt_path last``) to its new last step."""
    (tmp_path / "one_node").mkdir()
    base = strategy_run(tmp_path / "one_node", "ddp", steps=2)

    torchrun = tmp_path / "torchrun"
    torchrun.mkdir()
    cfg, port = reported_yaml(torchrun, 2), _free_port()
    env = {**os.environ, "PYTHONPATH": str(HELPERS_DIR), "MOTVLA_COLLECTIVE_TIMEOUT": "120"}
    procs, logs = [], []
    for node in (0, 1):
        argv = [sys.executable, "-m", "torch.distributed.run", "--nnodes", "2", "--nproc-per-node", "1",
                "--node-rank", str(node), "--master-addr", "127.0.0.1", "--master-port", port,
                "-m", "motvla.cli", "fit", "--config", str(cfg), f"--config={ROOT / 'configs/strategy/ddp.yaml'}",
                "--trainer.accelerator=cpu", "--trainer.devices=1", "--trainer.num_nodes=2"]  # fmt: skip
        logs.append(torchrun / f"node{node}.log")
        with logs[-1].open("w") as out:
            procs.append(subprocess.Popen(argv, stdout=out, stderr=subprocess.STDOUT, cwd=torchrun, env=env))
    _launched(procs, logs)
    _as_one_node_of_two(torchrun, base, "torchrun")

    slurm = tmp_path / "slurm"
    slurm.mkdir()
    cfg = reported_yaml(slurm, 2)
    c = yaml.safe_load(cfg.read_text())  # the shipped W&B logger (offline): the script names the job's group
    c["trainer"]["logger"] = yaml.safe_load((ROOT / "stages" / "de_sft.yaml").read_text())["trainer"][
        "logger"
    ]
    c["trainer"]["logger"]["init_args"]["save_dir"] = str(slurm)
    cfg.write_text(yaml.safe_dump(c))
    _sbatch(slurm, cfg, nodes=2, tasks_per_node=1)
    _as_one_node_of_two(slurm, base, "slurm_fit.sbatch")
    assert torch.load(slurm / "ckpt" / "last.ckpt", weights_only=True)["global_step"] == 2

    _sbatch(slurm, cfg, 1, 2, "--trainer.max_steps=4", restart=1)  # requeued on one node
    resumed = reports(slurm)
    assert [r["global_step"] for r in resumed] == [4, 4] and all(len(r["losses"]) == 2 for r in resumed)
    assert torch.load(slurm / "ckpt" / "last.ckpt", weights_only=True)["global_step"] == 4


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
