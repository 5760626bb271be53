"""``motvla data <kind>``: build or inspect webdataset shard sets (typed functions; see :mod:`motvla.cli.commands`)."""

from __future__ import annotations

import json
import time
from typing import Literal

from motvla.core.errors import ConfigError
from motvla.core.names import DType


def _summary(m: dict) -> None:
    keys = ("format", "num_samples", "num_shards", "sources", "modes", "filtered")
    print(json.dumps({k: m[k] for k in keys if k in m}, indent=2))
    if m.get("filtered"):
        print(f"[motvla data] filtered out {sum(m['filtered'].values())} input(s); reasons above")


def procedural(
    out: str,
    num: int = 2000,
    split: Literal["train", "val", "test"] = "train",
    seed: int = 0,
    image_size: int = 64,
    samples_per_shard: int = 256,
) -> None:
    """The procedural shapes VQA set (the embedded general data).

    Args:
        out: the shard directory to write.
        num: samples.
        split: which split's generator (disjoint scenes per split).
        seed: the generator's seed.
        image_size: image side in pixels.
        samples_per_shard: samples per tar shard.
    """
    from functools import partial

    from motvla.data.formats import VQA_FORMAT
    from motvla.data.procedural import procedural_sample
    from motvla.data.shards import write_shards

    make = partial(procedural_sample, split=split, seed=seed, image_size=image_size)
    _summary(
        write_shards(
            out,
            make,
            num,
            fmt=VQA_FORMAT,
            prefix=f"procedural-{split}",
            samples_per_shard=samples_per_shard,
            extra={"split": split, "seed": seed, "image_size": image_size},
            desc=f"procedural VQA ({split})",
        )
    )


def llava(
    annotations: str,
    image_root: str,
    out: str,
    max_answer_tokens: int = 16,
    long_answers: Literal["slow", "drop"] = "slow",
    source: str = "llava_ov",
    tokenizer_dir: str | None = None,
    samples_per_shard: int = 256,
) -> None:
    """LLaVA-OneVision-style JSON -> VQA shards.

    Args:
        annotations: the conversations JSON file (LLaVA's format).
        image_root: the directory its image paths are relative to.
        out: the shard directory to write.
        max_answer_tokens: answers (+ EOS) up to this length are fast samples (the domain expert's targets).
        long_answers: longer answers become slow (generalist dialogue) samples, or are dropped.
        source: the source name recorded on each sample (metrics are reported per source).
        tokenizer_dir: the tokenizer that counts answer tokens (default: the embedded Qwen2 one).
        samples_per_shard: samples per tar shard.
    """
    from motvla.data.formats import VQA_FORMAT
    from motvla.data.llava import llava_maker, read_items
    from motvla.data.shards import write_shards
    from motvla.model.prompting import load_tokenizer

    items = read_items(annotations)
    make = llava_maker(
        items, image_root, load_tokenizer(tokenizer_dir), max_answer_tokens=max_answer_tokens,
        long_answers=long_answers, source=source,
    )  # fmt: skip
    _summary(
        write_shards(
            out,
            make,
            len(items),
            fmt=VQA_FORMAT,
            prefix=source,
            samples_per_shard=samples_per_shard,
            extra={"input": str(annotations), "max_answer_tokens": max_answer_tokens},
            desc=f"LLaVA-OV {annotations}",
        )
    )


def maniskill(
    env: list[str],
    episodes: int,
    out: str,
    val_episodes: int | None = None,
    image_size: int = 64,
    seed: int = 0,
    workers: int = 2,
    vqa_stride: int = 2,
    distractors: int = 0,
    hold_steps: int = 0,
    until_kept: bool = False,
    max_attempts: int | None = None,
) -> None:
    """Motion-planned ManiSkill demos -> episode shards (stage 2), robot VQA shards (stage 1) and robot-scene
    descriptions (stage 0).

    Args:
        env: tasks, e.g. [StackCube-v1, PickCube-v1].
        episodes: demos attempted per task (train + val).
        out: the output root (one directory per task).
        val_episodes: of which validation (default 10%).
        image_size: camera image side in pixels.
        seed: first demonstration seed.
        workers: parallel demo processes.
        vqa_stride: one robot VQA sample every N frames.
        distractors: small cubes of other colours added to every scene (0-5, :mod:`motvla.sim.envs`); the
            task's directory is then ``<out>/<Env>-<N>Distractors-vK``.
        hold_steps: frames of holding still recorded after each demo's last planned action (zero motion, the
            gripper kept; recorded in the manifests): the planner stops on success, so no demo shows what comes
            after, while an evaluation episode goes on and scores its last step (success_at_end).
        until_kept: --episodes (and --val_episodes) count the demos kept, not the seeds attempted: seeds are tried
            until that many succeeded (PegInsertionSide's planner succeeds on about a third); the summary reports
            the yield either way.
        max_attempts: with --until_kept, the most seeds tried per split (default 10 per demo asked for).
    """
    check_maniskill_args(
        env, episodes, val_episodes, image_size, seed, workers, vqa_stride, distractors, hold_steps
    )
    if max_attempts is not None and (not until_kept or max_attempts < 1):
        raise ConfigError(
            f"--max_attempts {max_attempts} needs --until_kept true and must be >= 1. Nothing was generated."
        )
    from motvla.data.shards import worker_pool
    from motvla.sim.dataset import build_task_data

    pool = worker_pool(workers) if workers > 1 else None
    try:
        for env_id in env:
            summary = build_task_data(
                out,
                env_id,
                episodes,
                val_episodes=val_episodes,
                image_size=image_size,
                seed=seed,
                workers=workers,
                vqa_stride=vqa_stride,
                distractors=distractors,
                hold_steps=hold_steps,
                until_kept=until_kept,
                max_attempts=max_attempts,
                pool=pool,
            )
            print(json.dumps(summary, indent=2))
    finally:
        if pool is not None:
            pool.terminate()


def lerobot(
    repo_dir: str,
    out: str,
    camera: str | None = None,
    state_key: str = "observation.state",
    action_key: str = "action",
    env_state_key: str | None = None,
    image_size: int | None = None,
    val_episodes: int | None = None,
    vqa_stride: int = 2,
) -> None:
    """A local LeRobot dataset (v2.1 or v3.0: parquet + videos, meta/ with tasks and statistics) -> episode shards
    (stage 2) and, where its frames carry language (subtasks), robot VQA shards (stage 1). Nothing is downloaded.

    The dataset is checked as it is read (meta/info.json's keys and path templates, each episode's frame_index and
    timestamps against fps and the video's frames, the images): the first problem is named, nothing is written.

    Args:
        repo_dir: the dataset's root (the directory with meta/info.json).
        out: where episodes/{train,val} (and vqa/{train,val}) go: a new or empty directory, or an earlier output of
            this command, which is replaced whole (rebuilt when the dataset was edited since or the settings differ;
            kept as it is when neither changed); any other non-empty directory is refused. The summary's "output"
            says which happened.
        camera: the camera feature to take (default: the first, e.g. observation.images.top).
        state_key: the robot-state feature.
        action_key: the action feature.
        env_state_key: a feature kept as the privileged state (e.g. observation.environment_state).
        image_size: resize frames to this square size (default: keep).
        val_episodes: the first N episodes held out (default 10%).
        vqa_stride: one robot VQA sample every N frames.
    """
    from motvla.data.lerobot import convert

    print(json.dumps(convert(repo_dir, out, camera=camera, state_key=state_key, action_key=action_key,
                             env_state_key=env_state_key, image_size=image_size, val_episodes=val_episodes,
                             vqa_stride=vqa_stride), indent=2))  # fmt: skip


def to_lerobot(
    shards: str, out: str, fps: float = 20.0, video: bool = True, robot_type: str = "panda"
) -> None:
    """Episode shards (e.g. the ManiSkill demos made here) -> a LeRobot v3.0 dataset directory.

    Args:
        shards: an episode shard set, e.g. data/default/maniskill/PickCube-v1/episodes/train.
        out: the dataset directory to write: a new or empty directory, or an earlier export of this command, which is
            replaced whole (no file of it is left beside the new ones); any other non-empty directory is refused, and
            so is one equal to, inside or around --shards.
        fps: the frame rate recorded (ManiSkill's Panda tasks: 20 Hz control).
        video: frames as AV1 video as LeRobot records them (false: lossless PNGs in the parquet).
        robot_type: info.json's robot_type.
    """
    import os
    from pathlib import Path

    from motvla.data.lerobot import export

    # export refuses any non-empty --out but an earlier export, so one that held something was replaced
    earlier = Path(out).is_dir() and any(not e.startswith(".") for e in os.listdir(out))
    path = export(shards, out, fps=fps, video=video, robot_type=robot_type)
    print(f"[motvla data to-lerobot] -> {path} ({'replaced the earlier export whole' if earlier else 'new'})")


def scenes(shards: str, out: str, stride: int = 2, per_frame: int = 2) -> None:
    """Robot-scene descriptions of demo frames from their privileged state (stage 0's general data).

    ``motvla data maniskill`` and ``motvla data default`` write them beside each task's demos
    (``<Env-vN>/scenes/{train,val}``); this rewrites them for another episode set or sampling.

    Args:
        shards: an episode shard set with privileged state, e.g. data/default/maniskill/PickCube-v1/episodes/val.
        out: the shard directory to write.
        stride: questions on every N-th frame.
        per_frame: questions (of distinct kinds) per frame.
    """
    from pathlib import Path

    from motvla.data.robot_vqa import write_scene_vqa

    if stride < 1 or per_frame < 1:
        raise ConfigError(f"stride and per_frame must be >= 1, got {stride} and {per_frame}")
    _summary(write_scene_vqa(Path(shards), Path(out), stride, per_frame))


def check_maniskill_args(
    env: list[str],
    episodes: int,
    val_episodes: int | None,
    image_size: int,
    seed: int,
    workers: int,
    vqa_stride: int,
    distractors: int = 0,
    hold_steps: int = 0,
) -> None:
    """Every argument of ``motvla data maniskill`` checked before anything is generated, all problems in one
    error (an unknown env id used to be found only after the demos of the tasks before it, minutes later)."""
    from motvla.sim.dataset import VAL_SEED_OFFSET
    from motvla.sim.demos import EVAL_SEED_START
    from motvla.sim.tasks import TASKS

    problems = []
    if not env:
        problems.append(f"--env names no task (known: {sorted(TASKS)})")
    unknown = [e for e in env if e not in TASKS]
    if unknown:
        problems.append(
            f"unknown env id(s) {unknown}: no motion decomposition for them (known: {sorted(TASKS)})"
        )
    twice = sorted({e for e in env if env.count(e) > 1})
    if twice:
        problems.append(f"env id(s) given more than once: {twice}")
    if val_episodes is not None and val_episodes < 0:
        problems.append(f"--val_episodes must be >= 0, got {val_episodes}")
    n_val = val_episodes if val_episodes is not None else max(1, round(0.1 * episodes))
    if episodes - n_val < 1:
        problems.append(f"--episodes {episodes} leaves no training demos after {n_val} validation demos")
    if seed < 0:
        problems.append(f"--seed must be >= 0, got {seed}")
    elif seed * 1_000 + VAL_SEED_OFFSET + n_val >= EVAL_SEED_START:
        problems.append(f"--seed {seed} pushes demo seeds into the evaluation seeds (>= {EVAL_SEED_START})")
    for name, value in (("image_size", image_size), ("workers", workers), ("vqa_stride", vqa_stride)):
        if value < 1:
            problems.append(f"--{name} must be >= 1, got {value}")
    from motvla.sim.envs import MAX_DISTRACTORS

    if not 0 <= distractors <= MAX_DISTRACTORS:
        problems.append(
            f"--distractors must be between 0 and {MAX_DISTRACTORS} (one per colour), got {distractors}"
        )
    if hold_steps < 0:
        problems.append(f"--hold_steps must be >= 0, got {hold_steps}")
    if problems:
        raise ConfigError("; ".join(problems) + ". Nothing was generated; fix the arguments and rerun.")


def default(out: str = "data/default", workers: int = 2) -> None:
    """The embedded default data (shapes VQA + StackCube/PickCube demos), built once and reused.

    Args:
        out: the data root.
        workers: parallel demo processes.
    """
    from pathlib import Path

    from motvla.sim.dataset import build_default_data

    t = time.perf_counter()
    root = Path(build_default_data(out, workers=workers))
    print(f"[motvla data default] embedded default data ready in {root} ({time.perf_counter() - t:.0f}s)")
    for f in sorted(root.glob("maniskill/*/summary.json")):
        s = json.loads(f.read_text())
        print(
            f"  {s['env_id']}: kept {s['train']['kept']}/{s['train']['attempted']} train, "
            f"{s['val']['kept']}/{s['val']['attempted']} val demos"
        )


def stats(shards: str) -> None:
    """Normalisation statistics of an episode shard set (written into its manifest).

    Args:
        shards: the episode shard directory.
    """
    from motvla.data.stats import compute_episode_stats

    s = compute_episode_stats(shards)
    print(
        f"[motvla data stats] {s['num_episodes']} episodes, {s['num_frames']} frames -> {shards}/manifest.json"
    )


def cache_features(
    checkpoint: str,
    shards: str,
    out: str,
    batch_size: int = 64,
    device: str = "auto",
    dtype: DType = "float32",
    conditioning: Literal["domain_expert", "generalist"] = "domain_expert",
    prompts: Literal["first", "all"] = "first",
) -> None:
    """h^DE of every episode frame from a stage-1 checkpoint (stage 2's feature cache).

    Several processes share the work when launched together (``torchrun --nproc-per-node 8 -m motvla.cli data
    cache-features ...`` or ``srun``): each computes every N-th shard, rank 0 writes the manifest.

    Args:
        checkpoint: the stage-1 checkpoint (runs/de_sft/checkpoints/last.ckpt: a file or a sharded directory).
        shards: an episode shard set, e.g. data/default/maniskill/PickCube-v1/episodes/train.
        out: the feature-cache directory to write.
        batch_size: frames per fast-reasoning batch.
        device: where the backbone reasons: auto (this process's GPU, else the CPU), cpu, cuda:0, ...
        dtype: what the backbone reasons in: float32 (fp32), bfloat16 (bf16: half the memory; h^DE within bf16
            rounding), float16, or auto (bf16 where the device has it natively, else fp32).
        conditioning: domain_expert (h^DE of a stage-1 checkpoint), or generalist (the generalist-only baseline,
            "Bagel w/ DP": the hidden states of a stage-0 checkpoint's generalist at the prompt's last positions).
        prompts: first (h^DE with each episode's canonical task prompt) or all (one per paraphrase: P times the
            work and space; stage 2 with data.prompt_choice: random then varies the wording as stage 1 does).
    """
    from motvla.train.features import cache_features as run

    m = run(checkpoint, shards, out, batch_size=batch_size, device=device, dtype=dtype, conditioning=conditioning,
            prompts=prompts)  # fmt: skip
    if m is None:  # another rank writes the manifest
        print(f"[motvla data cache-features] this part of {out} is written")
        return
    print(
        f"[motvla data cache-features] {m['num_samples']} episodes with h^DE "
        f"({m['features']['num_queries']} x {m['features']['hde_dim']}, prompts: {prompts}) -> {out}"
    )


def inspect(shards: str) -> None:
    """Prints a shard set's manifest summary.

    Args:
        shards: the shard directory.
    """
    from motvla.data.shards import load_manifest

    _summary(load_manifest(shards))
