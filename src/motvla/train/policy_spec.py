"""What stage 2 records of the policy it trains: its :class:`~motvla.inference.spec.PolicySpec`, from the data's
manifest (task, control mode, camera, scene, statistics) and the stage's options (the expert, the schedule, the
sampler, where h^DE comes from and the backbone it was computed by)."""

from __future__ import annotations

from typing import Any

from motvla.inference.spec import UNRECORDED, PolicySpec


def stage2_spec(dm, cfg, scheduler: dict[str, Any], hp, conditioning: str, backbone: dict[str, Any] | None,
                backbone_image_size: int | None) -> PolicySpec:  # fmt: skip
    """``dm``: the stage's EpisodeDataModule (set up: its manifest, statistics and state keys); ``cfg``: the
    action expert's config; ``hp``: the stage's hyper-parameters (``sampler``, ``num_inference_steps``, ``hde``)."""
    manifest = dm.manifest
    return PolicySpec.from_dict(
        {
            "action_expert": cfg.to_dict(),
            "scheduler": scheduler,
            "sampler": hp.sampler,
            "num_inference_steps": hp.num_inference_steps,
            "hde": hp.hde,
            "conditioning": conditioning,
            "backbone": backbone,
            "backbone_image_size": backbone_image_size,
            "normalization": {k: dm.stats[k] for k in (*dm.state_keys, "actions")},
            "state_keys": list(dm.state_keys),
            "env_id": manifest.get("env_id"),
            "control_mode": manifest.get("control_mode"),
            "image_size": manifest.get("image_size"),
            "task_prompts": manifest.get("prompts"),
            "camera": manifest.get("camera", UNRECORDED),
            "scene": manifest.get("scene") or None,
            "extra_layout": manifest["extra_layout"] if "extra" in dm.state_keys else None,
            "tasks": _tasks(dm) if len(getattr(dm, "tasks", ())) > 1 else None,
        },
        "stage 2's policy (from the data's manifest and the model options)",
    )


def _tasks(dm) -> list[dict[str, Any]]:
    """Each task of a stage-2 mixture as a :class:`motvla.inference.spec.TaskSpec` records it."""
    out = []
    for t in dm.tasks:
        m = t.manifest
        out.append(
            {
                "name": t.name,
                "normalization": {k: t.stats[k] for k in (*dm.state_keys, "actions")},
                "env_id": m.get("env_id"),
                "control_mode": m.get("control_mode"),
                "task_prompts": list(m.get("prompts") or []),
                "camera": m.get("camera", UNRECORDED),
                "scene": m.get("scene") or None,
                "extra_layout": m["extra_layout"] if "extra" in dm.state_keys else None,
            }
        )
    return out
