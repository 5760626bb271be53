"""What the tests' shared fixtures are made of (tests/conftest.py builds each once per run, tests/helpers/shared.py).

- :func:`demo_like_episode` / :func:`write_episodes`: synthetic episodes with PickCube-v1's dimensions, as stage-2
  shards (the stage-2 tests' ``data``);
- :func:`write_shapes`: procedural VQA shards (the stage-1 tests' ``shapes``);
- :func:`train_stage1`: a stage-1 checkpoint of the debug preset after 2 steps, the shape of what stage 2 loads
  (``stage1``);
- :func:`write_features`: a feature cache of that checkpoint over a small episode set (the multi-process stage-2
  runs read it: the scale path).
"""

from pathlib import Path

import numpy as np

from motvla.data import write_shards
from motvla.data.formats import EPISODE_FORMAT, VQA_FORMAT, Episode
from motvla.data.procedural import procedural_sample
from motvla.data.stats import compute_episode_stats

STEPS = ["Move toward the red cube.", "Grasp the red cube.", "Pick it up and move it to the green goal."]
PROMPTS = ["Pick up the red cube and move it to the green goal.", "Lift the red cube to the green target."]
EXTRA_LAYOUT = {"keys": ["is_grasped", "tcp_pose", "goal_pos"], "dims": [1, 7, 3]}


def demo_like_episode(i: int, T: int = 12, hw: int = 64) -> Episode:
    """A smooth synthetic trajectory with PickCube's dimensions (robot state 25, privileged 42, actions 4)."""
    rng = np.random.default_rng(i)
    t = np.linspace(0, 1, T)[:, None]
    phase = rng.uniform(0, np.pi)
    actions = np.concatenate([np.sin(2 * np.pi * t + phase + k) for k in range(4)], 1).astype(np.float32)
    state = (np.cumsum(actions, 0) @ rng.normal(size=(4, 25))).astype(np.float32)
    # the privileged part carries what determines the next actions (phase and progress), as object poses do
    priv = np.concatenate([state, np.full((T, 9), phase, np.float32), np.repeat(t, 8, 1)], 1).astype(
        np.float32
    )
    return Episode(
        key=f"demo-{i:03d}",
        rgb=rng.integers(0, 255, (T, hw, hw, 3), dtype=np.uint8),
        state=state,
        actions=actions,
        step=np.minimum((t[:, 0] * 3).astype(np.int64), 2),
        step_texts=STEPS,
        task_prompts=PROMPTS,
        env_id="PickCube-v1",
        control_mode="pd_ee_delta_pos",
        seed=i,
        success=True,
        privileged=priv,
        # PickCube's image-mode extra: is_grasped, the tcp pose (the state's last 7), the goal (fixed per episode)
        extra=np.concatenate([np.zeros((T, 1)), state[:, 18:25], np.full((T, 3), phase)], 1).astype(
            np.float32
        ),
    )


def write_episodes(path, n, start=0, **kw):
    """``n`` demo-like episodes (seeds ``start``...) as stage-2 shards with their statistics."""
    write_shards(
        path,
        lambda i: demo_like_episode(start + i, **kw),
        n,
        fmt=EPISODE_FORMAT,
        prefix="demo",
        samples_per_shard=2,
        progress=False,
        extra={
            "env_id": "PickCube-v1",
            "control_mode": "pd_ee_delta_pos",
            "image_size": 64,
            "prompts": PROMPTS,
            "extra_layout": EXTRA_LAYOUT,
        },
    )
    compute_episode_stats(path, progress=False)
    return path


def write_ae_data(d: Path) -> Path:
    """4 training and 2 held-out demo-like episodes (``d/train``, ``d/val``)."""
    write_episodes(d / "train", 4)
    write_episodes(d / "val", 2, start=100)
    return d


def write_shapes(d: Path) -> Path:
    """Procedural VQA: 96 training and 32 held-out samples of 32 px (``d/train``, ``d/val``)."""
    for split, n in (("train", 96), ("val", 32)):
        write_shards(
            d / split,
            lambda i, split=split: procedural_sample(i, split=split, image_size=32),
            n,
            fmt=VQA_FORMAT,
            samples_per_shard=32,
            progress=False,
        )
    return d


def train_stage1(d: Path) -> Path:
    """A stage-1 checkpoint (``d/last.ckpt``) of the debug preset after 2 steps (the shape of what stage 2 loads),
    with the state token of stages/de_sft.yaml, trained on robot VQA of demo-like episodes and procedural VQA."""
    import lightning as L
    import torch

    from motvla.data import Source, VQADataModule
    from motvla.data.robot_vqa import episode_vqa_samples
    from motvla.data.stats import RunningStats
    from motvla.train.checkpointing import AtomicCheckpointIO
    from motvla.train.de_sft import DomainExpertSFT

    torch.manual_seed(0)
    eps = [demo_like_episode(i) for i in range(4)]
    robot = [s for ep in eps for s in episode_vqa_samples(ep, 2, [0])]
    stats = RunningStats()
    for ep in eps:
        stats.update(ep.state)
    write_shards(
        d / "robot", lambda i: robot[i], len(robot), fmt=VQA_FORMAT, progress=False,
        extra={"state_stats": stats.to_dict()},
    )  # fmt: skip
    write_shards(
        d / "vqa",
        lambda i: procedural_sample(i, split="train", image_size=32),
        32,
        fmt=VQA_FORMAT,
        samples_per_shard=32,
        progress=False,
    )
    dm = VQADataModule(
        train=[Source(str(d / "vqa")), Source(str(d / "robot"))],
        batch_size=8,
        num_workers=0,
        samples_per_epoch=16,
        state_dim=25,
    )
    trainer = L.Trainer(
        accelerator="cpu", max_steps=2, logger=False, enable_progress_bar=False, enable_model_summary=False,
        enable_checkpointing=False, num_sanity_val_steps=0, default_root_dir=d, plugins=[AtomicCheckpointIO()],
    )  # fmt: skip
    module = DomainExpertSFT(lr=1e-3, warmup_steps=1, total_steps=2, model_overrides={"state_dim": 25})
    trainer.fit(module, datamodule=dm)
    trainer.save_checkpoint(d / "last.ckpt")
    return d / "last.ckpt"


def write_features(d: Path, stage1: Path) -> Path:
    """Episodes for the multi-process stage-2 runs (4 training; one held-out shard of 13 windows, which 2 processes
    split unevenly) in ``d/episodes`` and their h^DE feature cache under ``stage1`` in ``d/features``."""
    from motvla.train.features import cache_features

    write_episodes(d / "episodes" / "train", 4)
    write_episodes(d / "episodes" / "val", 1, start=100, T=13)
    for split in ("train", "val"):
        cache_features(stage1, d / "episodes" / split, d / "features" / split, progress=False)
    return d
