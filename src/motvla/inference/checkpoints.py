"""Stage checkpoints read without Lightning: the file, the frozen base's fingerprint, a stage-1 backbone rebuilt
from its recorded base.

A stage-1 checkpoint holds only what was trained (the expert, queries, state token, LoRA adapters, ...) and the
identity of its frozen base: the model source (preset + seed, HF / BAGEL / motvla directory), the
``model_overrides``, the variant and the fingerprint of every frozen tensor. :func:`build_stage1_backbone`
rebuilds that base the way stage 1 built it (stage 1 calls it too), :func:`load_stage1` checks it against the
fingerprint and fills in the trained tensors.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import torch

from motvla.core.errors import CheckpointError, ConfigError, MissingPathError
from motvla.inference.checkpoint_files import (  # noqa: F401  (the names this module has always had)
    DEEPSPEED_GLOBALS,
    CorruptCheckpointError,
    UnsafeCheckpointError,
    check_checkpoint_file,
    check_sharded_checkpoint,
    dcp_errors,
    read_checkpoint,
    safe_deepspeed_load,
    safe_load,
    safe_load_planner,
    safe_types,
    sharded_format,
)
from motvla.inference.fingerprints import (  # noqa: F401
    FILES_PREFIX,
    MODEL_SOURCES,
    SOURCES,
    base_fingerprint,
    files_fingerprint,
    fingerprint,
    recorded_kind,
    trained_fingerprint,
)
from motvla.inference.placement import DeviceBuild, Placement
from motvla.model import MoTVLA
from motvla.model.backbone import EXPERT_SIDE, component_of
from motvla.model.config import overrides_dict
from motvla.model.lora import add_lora


def stage1_source(hp: dict[str, Any]) -> str:
    """A stage-1 run's model source in words (``bagel_dir=/models/BAGEL``, ``preset=debug,init_seed=0``)."""
    for k in MODEL_SOURCES:
        if hp.get(k):
            return f"{k}={hp[k]}"
    return f"preset={hp.get('preset')},init_seed={hp.get('init_seed', 0)}"


def build_stage1_backbone(hp: dict[str, Any], sharding: Any = None) -> MoTVLA:
    """The backbone a stage-1 run starts from: its model source with ``model_overrides``, built under
    ``init_seed`` (random parts are a function of it), re-initialised for the ``scratch`` variant, with LoRA
    adapters injected when ``lora_rank > 0``. ``hp`` holds :class:`motvla.train.de_sft.DomainExpertSFT`'s
    arguments.

    With ``sharding`` (a strategy's ``sharded_build()``: :class:`motvla.train.strategies.FSDP2Build` or
    :class:`motvla.train.strategies.Zero3Build`) a model read from weight directories is built into each process's part
    and never whole (:func:`motvla.model.loading.build`); a preset, the ``scratch`` variant and LoRA (adapters
    attach to a whole model) are built whole, and the strategy shards them (check with
    :func:`is_sharded_build`)."""
    from motvla.model import loading

    overrides = overrides_dict(hp.get("model_overrides"))
    lora = hp.get("lora_rank", 0) > 0
    sharded = sharding is not None and not lora and hp.get("variant", "expert") != "scratch"
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(hp.get("init_seed", 0))
        if hp.get("generalist_dir"):
            plan = loading.plan_generalist(hp["generalist_dir"], vision_dir=hp.get("vision_dir"), **overrides)
        elif hp.get("bagel_dir"):
            plan = loading.plan_bagel(hp["bagel_dir"], **overrides)
        elif hp.get("init_dir"):
            plan = loading.plan_pretrained(hp["init_dir"], **overrides)
        elif hp.get("generalist_ckpt"):
            plan = None
            model = stage0_generalist(hp["generalist_ckpt"], overrides)
        else:
            plan = None
            model = MoTVLA.from_preset(hp.get("preset") or "debug", **overrides)
        if plan is not None:
            sharded = sharded and plan.lora_dir is None
            model = loading.build(MoTVLA, plan, sharding if sharded else None)
        if hp.get("variant", "expert") == "scratch":
            reinit_generalist(model)
    if lora:
        add_lora(model, hp["lora_rank"], hp.get("lora_alpha", 16))
    return model


def stage0_generalist(path: str | os.PathLike, overrides: dict[str, Any]) -> MoTVLA:
    """The backbone stage 1 starts from a stage-0 checkpoint (``generalist_pretrain``): stage 0's trained generalist
    (language model, vision tower, connector), the expert mirrored from it. Overrides may change only what stage 0
    did not train: the expert's side (queries, QK-norm, the state token)."""
    model, _ = load_stage1(path, stage="generalist_pretrain")
    if overrides:
        allowed = {"num_queries", "expert_qk_norm", "state_dim"}
        bad = sorted(set(overrides) - allowed)
        if bad:
            raise ConfigError(
                f"model_overrides {bad} would change the stage-0 generalist of {path}; with generalist_ckpt only "
                f"the expert's side may be overridden ({sorted(allowed)})."
            )
        model = _with_expert_overrides(model, overrides)
    model.mirror_expert()
    return model.train().requires_grad_(True)


def _with_expert_overrides(model: MoTVLA, overrides: dict[str, Any]) -> MoTVLA:
    """``model`` rebuilt with expert-side config overrides, the generalist side's weights carried over."""
    new = MoTVLA(model.config.replace(**overrides), tokenizer=model.tokenizer)
    keep = {k: v for k, v in model.state_dict().items() if component_of(k) not in EXPERT_SIDE}
    new.load_state_dict(keep, strict=False)
    return new


def is_sharded_build(model: torch.nn.Module) -> bool:
    """Whether ``model`` came out of :func:`build_stage1_backbone` already sharded (FSDP2 units, ZeRO-3
    partitions)."""
    from torch.distributed.fsdp import FSDPModule

    return isinstance(model, FSDPModule) or any(hasattr(p, "ds_tensor") for p in model.parameters())


def reinit_generalist(model: MoTVLA) -> None:
    """The ``scratch`` ablation: a randomly initialised generalist (and vision), expert mirrored from it."""
    model.init_weights()
    if model.vision is not None:
        model.vision.encoder.apply(model.vision.encoder._init_weights)
    model.mirror_expert()


STAGE_CONFIGS = {"de_sft": "stages/de_sft.yaml", "generalist_pretrain": "stages/generalist_pretrain.yaml"}
"""The stages whose checkpoints hold a backbone, and the stage file that trains each."""
STAGE_NAMES = {"de_sft": "stage 1", "generalist_pretrain": "stage 0"}


def check_stage1(
    meta: dict[str, Any] | None, model: MoTVLA, base_hash: str | None, source: str, stage: str = "de_sft"
) -> None:
    """Raises unless ``meta`` (a checkpoint's ``motvla`` section) is a checkpoint of ``stage`` (stage 1, or stage
    0's ``generalist_pretrain``) of this base (same fingerprint) in this prompt format."""
    if meta is None or meta.get("stage") != stage:
        raise CheckpointError(
            f"this checkpoint was not written by the {stage} stage (no 'motvla' section with stage {stage!r}); "
            f"pass a checkpoint from `motvla fit --config {STAGE_CONFIGS[stage]}`."
        )
    if meta["base_hash"] != base_hash:
        raise CheckpointError(
            f"the checkpoint was trained on another frozen base ({meta['base_source']}, hash "
            f"{str(meta['base_hash'])[:12]}) than this run builds ({source}, hash {str(base_hash)[:12]}); "
            "use the same model source and init_seed as the run that wrote it."
        )
    # Checkpoints from before prompt formats existed were all ChatML.
    fmt = meta.get("config", {}).get("prompt_format", "chatml")
    if fmt != model.config.prompt_format:
        raise CheckpointError(
            f"the checkpoint was trained with prompt format {fmt!r} but this run builds "
            f"{model.config.prompt_format!r}; a checkpoint is reasoned with its own format: drop the "
            "prompt_format override (or set model_overrides.prompt_format to the checkpoint's)."
        )


def stage1_saved_names(model: MoTVLA | None, trainable: list[str] | set[str]) -> list[str]:
    """What a stage-1 checkpoint holds: the trained parameters and the state token's scaling (data statistics)."""
    extra = []
    if model is not None and model.state_encoder is not None:
        extra = [f"state_encoder.{n}" for n, _ in model.state_encoder.named_buffers()]
    return sorted({*trainable, *extra})


def check_trained_keys(want: set[str], have: set[str]) -> None:
    if want != have:
        missing, extra = sorted(want - have), sorted(have - want)
        raise CheckpointError(
            f"the checkpoint's trained parameters differ from this run's: missing {missing[:5]}, unexpected "
            f"{extra[:5]}. Was it trained with another `trainable` / `lora_rank` setting?"
        )


def load_stage1(
    path: str | os.PathLike, stage: str = "de_sft", place: Placement | None = None
) -> tuple[MoTVLA, dict[str, Any]]:
    """The backbone of a stage-1 checkpoint (or, with ``stage="generalist_pretrain"``, of stage 0's): the frozen
    base rebuilt from its recorded source, checked against the recorded fingerprint, with the trained tensors
    loaded, then placed (``place``: device and dtype, :mod:`motvla.inference.placement`; default the CPU in fp32).
    Returns (model in eval mode, the checkpoint's ``motvla`` section + ``path``, ``global_step`` and
    ``trained_hash``, the fingerprint of the loaded backbone, taken in the stored precision before the cast).

    With ``place``, a base read from weight directories is built straight onto the device in the dtype
    (:class:`motvla.inference.placement.DeviceBuild`: on the meta device, then each tensor of the files read and
    cast into place; no fp32 copy on the host), and its fingerprints are taken by reading the stored tensors again
    one at a time, so they are those of a CPU build. A preset, the ``scratch`` variant and LoRA (adapters attach to
    a whole model) are built on the CPU in fp32 and then moved."""
    p = Path(path)
    config = STAGE_CONFIGS[stage]
    if not p.exists():
        name = STAGE_NAMES[stage]
        raise MissingPathError(
            f"no {name} checkpoint at {p}; train {name} first (`motvla fit --config {config}`, which writes "
            f"runs/{stage}/checkpoints/last.ckpt) or point the option at an existing one."
        )
    ckpt = read_checkpoint(p)
    meta = ckpt.get("motvla")
    if "hyper_parameters" not in ckpt or (meta or {}).get("stage") != stage:
        found = (meta or {}).get("stage")
        raise CheckpointError(
            f"{p} is not a {stage} checkpoint (its 'motvla' section names stage {found!r}); pass the checkpoint "
            f"of `motvla fit --config {config}`."
        )
    hp = ckpt["hyper_parameters"]
    build = DeviceBuild(place) if place is not None else None
    model = build_stage1_backbone(hp, sharding=build)
    on_device = build is not None and build.used  # else built on the CPU in fp32: moved at the end
    trained = set(meta["trainable"])
    base_hash = None
    if hp.get("variant", "expert") != "generalist":
        kind = recorded_kind(meta.get("base_hash"))
        frozen = [(n, q) for n, q in model.named_parameters() if n not in trained]
        if on_device and kind == "tensors":  # an older checkpoint hashed the frozen bytes: read them again
            frozen = build.stored_state([n for n, _ in frozen])
        elif on_device:  # names, shapes and the dtype they are stored in
            frozen = [
                (n, torch.empty(q.shape, dtype=build.build_dtypes[n], device="meta")) for n, q in frozen
            ]
        base_hash = base_fingerprint(hp, frozen, kind)
    check_stage1(meta, model, base_hash, stage1_source(hp), stage)
    # the backbone's tensors are the `model.` ones (stage 0 also keeps its auxiliary scene head, for resuming)
    sd = {
        k.removeprefix("model."): v for k, v in ckpt["state_dict"].items() if not k.startswith("scene_head.")
    }
    want = set(stage1_saved_names(model, trained))
    if p.is_dir():  # a DeepSpeed directory also holds the model's other buffers (rebuilt with the model)
        buffers = {n for n, _ in model.named_buffers()}
        sd = {k: v for k, v in sd.items() if k in want or k not in buffers}
    check_trained_keys(want, set(sd))
    _, unexpected = model.load_state_dict(sd, strict=False)  # the frozen base is already in place
    assert not unexpected, unexpected  # check_trained_keys ran first
    model = model.eval().requires_grad_(False)
    if on_device:  # the weights as stored (fp32), read again tensor by tensor: the hash a CPU build gives
        stored = build.stored_state(sorted(build.build_dtypes), override=sd)
        trained_hash = fingerprint((f"model.{k}", v) for k, v in stored)
    else:
        trained_hash = trained_fingerprint(model)
    ref = {"path": str(p.resolve()), "global_step": ckpt.get("global_step"), "trained_hash": trained_hash}
    if place is not None and not on_device:
        model = place.place(model)
    return model, {**meta, **ref}


def backbone_ref(meta: dict[str, Any]) -> dict[str, Any]:
    """What a stage-2 checkpoint or feature cache records about the stage-1 backbone it used (or, for the
    generalist-only baseline, the stage-0 checkpoint: ``stage`` names which)."""
    return {
        **{k: meta[k] for k in ("path", "base_hash", "trained_hash", "global_step")},
        "stage": meta["stage"],
    }
