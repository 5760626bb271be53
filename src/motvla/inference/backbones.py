"""The stage-1 backbone a policy reasons with: read from a training run's checkpoint (:func:`load_backbone`, once per
process) or from an exported policy's ``backbone/`` directory (:func:`exported_backbone`, checked against its
weights' headers before anything is built), and checked against the hash the policy recorded."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from motvla.core.errors import CheckpointError
from motvla.inference.placement import Placement

LOADED: dict[tuple[str, str, str], Any] = {}
"""Stage-1 backbones loaded in this process, by (checkpoint, stage, placement): policies on one backbone share it."""


def exported_backbone(path: Path, trained_hash: str | None, place: Placement | None = None):
    """The stage-1 backbone an exported policy directory holds, checked against the hash the policy recorded (on
    the weights as stored), built straight onto ``place``'s device in its dtype
    (:class:`motvla.inference.placement.DeviceBuild`; default the CPU in fp32)."""
    from motvla.inference.checkpoints import fingerprint, trained_fingerprint
    from motvla.inference.placement import DeviceBuild
    from motvla.model import MoTVLA, loading

    plan = check_backbone_dir(path)  # what from_pretrained would build, checked against the files first
    build = DeviceBuild(place) if place is not None and plan.lora_dir is None else None
    model = loading.build(MoTVLA, plan, build).eval().requires_grad_(False)
    if (
        build is not None
    ):  # built on the device: the stored tensors read again one at a time (fp32, as stored)
        got = fingerprint((f"model.{k}", v) for k, v in build.stored_state(sorted(build.build_dtypes)))
    else:
        got = trained_fingerprint(model)
    if trained_hash is not None and got != trained_hash:
        raise CheckpointError(
            f"the exported backbone {path} holds other weights (hash {got[:12]}) than the policy was trained with "
            f"({trained_hash[:12]}); export the policy again."
        )
    return place.place(model) if place is not None and build is None else model


def check_backbone_dir(path: Path):
    """Checks an exported policy's backbone directory (``save_pretrained``'s) against its ``model.safetensors``
    headers before anything is built: the layer counts against the layers the weights hold, then every key and
    shape against a build on the meta device (:func:`motvla.model.loading.check_plan`, which ``from_pretrained``
    also runs). A config that does not describe the weights (a huge ``hidden_size``, a value of the wrong type)
    is a :class:`~motvla.model.weights.CheckpointError` naming the file, with nothing allocated. Returns the
    checked :class:`motvla.model.loading.BuildPlan` (what ``from_pretrained`` builds)."""
    import re

    from motvla.model import MoTVLA, loading

    config = Path(path) / "config.json"
    try:
        plan = loading.plan_pretrained(path)  # the config and the files' headers: nothing else is read
        c = plan.config
        counts = [("layers", c.num_hidden_layers, "num_hidden_layers")]
        if c.vision is not None:
            counts.append(
                ("vision.encoder.encoder.layers", c.vision.num_hidden_layers, "vision.num_hidden_layers")
            )
        for prefix, declared, field in counts:
            found = {
                int(m.group(1)) for k in plan.weights if (m := re.match(rf"{re.escape(prefix)}\.(\d+)\.", k))
            }
            if len(found) != declared:
                raise CheckpointError(
                    f"{config}: {field} is {declared!r} but {path}/model.safetensors holds {len(found)} such layers; "
                    "the config does not describe these weights (export the policy again). Nothing was built."
                )
        loading.check_plan(MoTVLA, plan)  # every key and shape, against the headers, on the meta device
    except CheckpointError as e:
        if str(config) in str(e):
            raise
        raise CheckpointError(f"{config} does not describe the weights beside it: {e}") from e
    except FileNotFoundError:
        raise
    except Exception as e:  # only the config file feeds this: whatever it raises, the file is bad
        raise CheckpointError(
            f"{config} is not a backbone config this motvla builds ({type(e).__name__}: {e}); export the policy "
            "again. Nothing was built."
        ) from e
    return plan


def load_backbone(path: str, trained_hash: str | None, stage: str = "de_sft", place: Placement | None = None):
    """The stage-1 backbone of checkpoint ``path`` (once per process and placement), checked against the hash the
    policy recorded."""
    from motvla.inference.checkpoints import load_stage1

    key = (path, stage, str(place or ""))
    if key not in LOADED:
        LOADED[key] = load_stage1(path, stage=stage, place=place)
    model, meta = LOADED[key]
    if trained_hash is not None and meta["trained_hash"] != trained_hash:
        raise CheckpointError(
            f"the stage-1 checkpoint {path} holds other weights (hash {meta['trained_hash'][:12]}) than the backbone "
            f"the policy was trained with ({trained_hash[:12]}); pass the stage-1 checkpoint it was trained on "
            "(backbone_ckpt)."
        )
    return model
