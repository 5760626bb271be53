"""``motvla export``: a stage checkpoint (one ``.ckpt`` file, or the sharded directory DeepSpeed ZeRO or FSDP2
writes) consolidated into a directory that loads without Lightning and without the training code's strategy.

- Stage 1 (``de_sft``) -> a :meth:`motvla.MoTVLA.save_pretrained` directory: ``config.json``, ``model.safetensors``
  (the whole backbone: the frozen base rebuilt from its recorded source and checked against its fingerprint,
  plus the trained tensors), the tokenizer files, and ``motvla_export.json`` (what it was exported from: the
  stage, step, base source and hashes). :meth:`motvla.MoTVLA.from_pretrained` loads it strictly.
- Stage 2 (``ae_dp``) -> ``policy.json`` (the action expert's config, the scheduler, the normalisation statistics,
  the state keys, the task, ...), ``action_expert.safetensors`` (the EMA weights) and, unless the policy reasons
  with no backbone (``hde: none``), ``backbone/``: the stage-1 backbone it was trained on, exported as above.
  :meth:`motvla.policy.Policy.from_checkpoint` loads the directory.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

from motvla.locks import OutputLock, temp_path, write_json_atomic

EXPORT_INFO = "motvla_export.json"
POLICY_CONFIG = "policy.json"
POLICY_WEIGHTS = "action_expert.safetensors"


def export(ckpt: str | os.PathLike, out: str | os.PathLike, merge_lora: bool = False) -> Path:
    """Writes ``out`` from the stage-1 or stage-2 checkpoint ``ckpt`` (file or sharded directory); returns ``out``."""
    from motvla.inference.checkpoints import read_checkpoint

    src, out = Path(ckpt), Path(out)
    if not src.exists():
        raise FileNotFoundError(
            f"no checkpoint at {src}; pass a stage checkpoint (runs/<stage>/checkpoints/last.ckpt: a file, or the "
            "directory DeepSpeed / FSDP2 write)."
        )
    if out.resolve() == src.resolve() or src.resolve() in out.resolve().parents:
        raise ValueError(f"--out {out} must be outside the checkpoint {src}")
    meta = read_checkpoint(src, weights=False).get("motvla") or {}
    stage = meta.get("stage")
    if stage == "de_sft":
        with OutputLock(out, what="motvla export"):
            _export_stage1(src, out, merge_lora)
    elif stage == "ae_dp":
        with OutputLock(out, what="motvla export"):
            _export_policy(src, out, meta, merge_lora)
    else:
        raise ValueError(
            f"{src} is not a motvla stage checkpoint (its 'motvla' section names stage {stage!r}, expected 'de_sft' "
            "or 'ae_dp'); pass a checkpoint written by `motvla fit --config stages/<stage>.yaml`."
        )
    return out


def _write_json(path: Path, obj: Any) -> None:
    write_json_atomic(path, obj, indent=2, default=str)


def _export_stage1(src: Path, out: Path, merge_lora: bool) -> dict[str, Any]:
    from motvla.inference.checkpoints import load_stage1
    from motvla.model.loading import _save

    model, meta = load_stage1(src)
    _save(model, out, merge_lora)  # under the caller's lock (save_pretrained would take it again)
    info = {
        "stage": "de_sft",
        "exported_from": str(src.resolve()),
        "global_step": meta.get("global_step"),
        "trained_hash": meta.get("trained_hash"),
        "base_hash": meta.get("base_hash"),
        "base_source": meta.get("base_source"),
        "trainable": meta.get("trainable"),
    }
    _write_json(out / EXPORT_INFO, info)
    return info


def _export_policy(src: Path, out: Path, meta: dict[str, Any], merge_lora: bool) -> None:
    from safetensors.torch import save_file

    weights = {k: v.detach().contiguous().cpu() for k, v in meta["ema_state_dict"].items()}
    config = {k: v for k, v in meta.items() if k != "ema_state_dict"}
    if meta.get("hde") != "none":
        ref = meta.get("backbone") or {}
        if not ref.get("path"):
            raise ValueError(f"{src} records no stage-1 backbone; it cannot be exported with its reasoning")
        backbone = Path(ref["path"])
        if not backbone.exists():
            raise FileNotFoundError(
                f"{src} was trained on the stage-1 checkpoint {backbone}, which is not there any more; the exported "
                "policy needs that backbone. Restore it (or export it from where it is: the path is recorded)."
            )
        (out / "backbone").mkdir(parents=True, exist_ok=True)
        info = _export_stage1(backbone, out / "backbone", merge_lora)
        if ref.get("trained_hash") and info["trained_hash"] != ref["trained_hash"]:
            raise ValueError(
                f"the stage-1 checkpoint {backbone} now holds other weights (hash {info['trained_hash'][:12]}) than "
                f"the policy was trained with ({ref['trained_hash'][:12]})."
            )
        config["backbone"] = {**ref, "path": "backbone"}  # relative to the exported directory
    out.mkdir(parents=True, exist_ok=True)
    tmp = temp_path(out / POLICY_WEIGHTS)
    save_file(weights, str(tmp), metadata={"format": "pt"})
    os.replace(tmp, out / POLICY_WEIGHTS)
    _write_json(out / POLICY_CONFIG, {"exported_from": str(src.resolve()), **config})


def save_policy(policy, out: str | os.PathLike) -> Path:
    """Writes a live :class:`~motvla.policy.Policy` as the directory ``motvla export`` writes from a checkpoint
    (``policy.json``, ``action_expert.safetensors``, the backbone under ``backbone/`` if it reasons), which
    ``Policy.from_checkpoint`` and ``motvla serve --checkpoint`` load without Lightning."""
    from safetensors.torch import save_file

    from motvla.inference.checkpoints import trained_fingerprint

    out = Path(out)
    p = policy
    config: dict[str, Any] = {
        "stage": "ae_dp",
        "action_expert": p.expert.config.to_dict(),
        "scheduler": dict(p.scheduler_config),
        "normalization": {**{k: p.state_norm[k].stats for k in p.state_keys}, "actions": p.action_norm.stats},
        "state_keys": list(p.state_keys),
        "hde": p.hde,
        "conditioning": p.conditioning,
        "task_prompts": list(p.task_prompts),
        "control_mode": p.control_mode,
        "env_id": p.env_id,
        "image_size": p.image_size,
        "camera": p.camera,
        "scene": p.scene,
        "extra_layout": p.extra_layout,
        "sampler": p.sampler,
        "num_inference_steps": p.num_inference_steps,
        "n_action_steps": p.n_action_steps,
        "reason_every": p.reason_every,
    }
    with OutputLock(out, what="motvla save_policy"):
        if p.hde != "none":
            from motvla.model.loading import _save

            (out / "backbone").mkdir(parents=True, exist_ok=True)
            _save(p.backbone, out / "backbone", False)
            config["backbone"] = {"path": "backbone", "trained_hash": trained_fingerprint(p.backbone)}
        out.mkdir(parents=True, exist_ok=True)
        weights = {k: v.detach().contiguous().cpu() for k, v in p.expert.state_dict().items()}
        tmp = temp_path(out / POLICY_WEIGHTS)
        save_file(weights, str(tmp), metadata={"format": "pt"})
        os.replace(tmp, out / POLICY_WEIGHTS)
        _write_json(out / POLICY_CONFIG, config)
    return out


def read_policy_dir(path: Path) -> dict[str, Any]:
    """The stage-2 ``motvla`` section of an exported policy directory (``ema_state_dict`` from its safetensors)."""
    from safetensors.torch import load_file

    from motvla.model.weights import read_json

    meta = read_json(path / POLICY_CONFIG, "an exported policy directory has a policy.json")
    if not (path / POLICY_WEIGHTS).is_file():
        raise FileNotFoundError(f"{path} has a {POLICY_CONFIG} but no {POLICY_WEIGHTS}; export it again")
    meta["ema_state_dict"] = load_file(str(path / POLICY_WEIGHTS))
    return meta
