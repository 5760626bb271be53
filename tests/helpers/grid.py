"""What the grid tests (tests/test_ablation.py, tests/test_manipulation.py) run on: a small data root in the layout
``motvla ablate`` and the manipulation table read, and a ``run`` for StepRunner that runs each command in this
process."""

from pathlib import Path

import yaml

from helpers.episodes import scene_episode
from motvla.data.formats import EPISODE_FORMAT, VQA_FORMAT
from motvla.data.procedural import procedural_sample
from motvla.data.robot_vqa import write_robot_vqa, write_scene_vqa
from motvla.data.shards import write_shards
from motvla.data.stats import compute_episode_stats
from motvla.sim.tasks import task


def run_without_meteor(ran: list):
    """A ``run`` for StepRunner that records each command and runs it in this process, with METEOR off in the
    stage file's ReasoningMetrics (it starts a JVM per run, 5-10 s; tests/test_metrics.py checks the scores)."""
    from motvla.cli import main

    def run(argv):
        ran.append(argv)
        if "--config" in argv:
            path = Path(argv[argv.index("--config") + 1])
            cfg = yaml.safe_load(path.read_text())
            for cb in cfg.get("trainer", {}).get("callbacks") or []:
                if cb["class_path"].endswith("ReasoningMetrics"):
                    cb["init_args"] = {**(cb.get("init_args") or {}), "meteor": False}
            path.write_text(yaml.safe_dump(cfg, sort_keys=False))
        main(argv)

    return run


def write_grid_data(root, val_frames=24):
    """A grid's data root under ``root``: procedural shapes VQA, and for PickCube and StackCube synthetic episodes
    (:func:`helpers.episodes.scene_episode`) with their robot VQA and scene descriptions. ``val_frames``: the
    held-out episodes' length (the held-out robot and scene VQA is one sample per 2 frames)."""
    for split, n in (("train", 48), ("val", 16)):
        write_shards(root / "shapes" / split, lambda i, s=split: procedural_sample(i, split=s, image_size=32), n,
                     fmt=VQA_FORMAT, samples_per_shard=64, progress=False)  # fmt: skip
    for env_id in ("PickCube-v1", "StackCube-v1"):
        spec, d = task(env_id), root / "maniskill" / env_id
        for split, seeds in (("train", range(4)), ("val", range(100, 102))):
            eps = [scene_episode(env_id, s, T=24 if split == "train" else val_frames) for s in seeds]
            write_shards(d / "episodes" / split, lambda i, e=eps: e[i], len(eps), fmt=EPISODE_FORMAT,
                         samples_per_shard=2, progress=False,
                         extra={"env_id": env_id, "split": split, "image_size": 32, "control_mode": spec.control_mode,
                                "steps": list(spec.steps), "prompts": list(spec.prompts)})  # fmt: skip
        stats = compute_episode_stats(d / "episodes" / "train", progress=False)["state"]
        write_robot_vqa(d / "episodes" / "train", d / "vqa" / "train", 2, [0, 1], False, stats)
        write_robot_vqa(d / "episodes" / "val", d / "vqa" / "val", 2, [0], False, stats)
        write_robot_vqa(d / "episodes" / "val", d / "vqa" / "val_alt", 2, [1], False, stats)
        compute_episode_stats(d / "episodes" / "val", progress=False)
        write_scene_vqa(d / "episodes" / "train", d / "scenes" / "train", 2, progress=False)
        write_scene_vqa(d / "episodes" / "val", d / "scenes" / "val", 2, progress=False)
    return root
