"""Robot VQA shards written from episode shard sets, with no simulator: the motion-step questions of stage 1
("Your meta task is: <task>" + frame -> the motion step at that frame) and the robot-scene descriptions of stage 0
(:mod:`motvla.data.scenes`). ``motvla data maniskill`` writes them after its demos, ``motvla data lerobot`` after a
conversion, and ``motvla data scenes`` on its own."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

from motvla.data.formats import VQA_FORMAT, Episode, VQASample
from motvla.data.scenes import episode_scene_samples
from motvla.data.shards import IndexedStream, load_manifest, read_episodes, write_shards
from motvla.model.prompting import META_TEMPLATE


def episode_vqa_samples(ep: Episode, stride: int, prompt_indices: list[int]) -> list[VQASample]:
    """Robot VQA samples of one episode: "Your meta task is: <task>" + frame t -> the motion step at t."""
    out = []
    for j, t in enumerate(range(0, len(ep.step), stride)):
        p = ep.task_prompts[prompt_indices[j % len(prompt_indices)]]
        out.append(
            VQASample(
                key=f"{ep.key}-t{t:04d}",
                prompt=META_TEMPLATE.format(task=p),
                answer=ep.step_texts[int(ep.step[t])],
                source=f"maniskill/{ep.env_id}",
                mode="fast",
                images=[ep.rgb[t]],
                state=ep.state[t],
            )
        )
    return out


def write_robot_vqa(
    ep_dir: Path,
    out: Path,
    stride: int,
    prompt_indices: list[int],
    progress: bool = True,
    state_stats: dict | None = None,
) -> dict:
    """Robot VQA shards from an episode shard set: one sample every ``stride`` frames of every episode, each
    with the frame's robot state. ``state_stats`` (the training episodes' ``stats.state``) go into the
    manifest: stage 1 scales the state token's input with them."""

    def stream() -> Iterator[VQASample]:
        for ep in read_episodes(ep_dir):
            yield from episode_vqa_samples(ep, stride, prompt_indices)

    n = sum(-(-ep.state.shape[0] // stride) for ep in read_episodes(ep_dir, load_rgb=False))
    return write_shards(
        out,
        IndexedStream(stream),
        n,
        fmt=VQA_FORMAT,
        prefix="robot",
        samples_per_shard=512,
        extra={
            "episodes": str(ep_dir),
            "episodes_camera": load_manifest(ep_dir).get("camera"),
            "stride": stride,
            "prompt_indices": prompt_indices,
            "state_stats": state_stats,
        },
        desc=f"robot VQA {out.parent.parent.name}/{out.name}",
        progress=progress,
    )


def write_scene_vqa(ep_dir: Path, out: Path, stride: int, per_frame: int = 2, progress: bool = True) -> dict:
    """Robot-scene description shards (:mod:`motvla.data.scenes`) of an episode shard set: ``per_frame`` questions
    on every ``stride``-th frame, answered from the frame's privileged state. The manifest names its episodes as
    ``scenes_of`` (not ``episodes``, which marks the motion-step sets stage 0 refuses)."""

    def stream() -> Iterator[VQASample]:
        for ep in read_episodes(ep_dir):
            yield from episode_scene_samples(ep, stride, per_frame)

    n = sum(-(-ep.state.shape[0] // stride) * per_frame for ep in read_episodes(ep_dir, load_rgb=False))
    return write_shards(
        out,
        IndexedStream(stream),
        n,
        fmt=VQA_FORMAT,
        prefix="scenes",
        samples_per_shard=512,
        extra={"scenes_of": str(ep_dir), "stride": stride, "per_frame": per_frame},
        desc=f"robot scenes {out.parent.parent.name}/{out.name}",
        progress=progress,
    )
