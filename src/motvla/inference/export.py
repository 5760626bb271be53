"""``motvla export``: a stage checkpoint (one ``.ckpt`` file, or the sharded directory DeepSpeed ZeRO or FSDP2
writes) consolidated into a directory that loads without Lightning and without the training code's strategy.

- Stage 1 (``de_sft``) -> a :meth:`motvla.MoTVLA.save_pretrained` directory: ``config.json``, ``model.safetensors``
  (the whole backbone: the frozen base rebuilt from its recorded source and checked against its fingerprint,
  plus the trained tensors), the tokenizer files, and ``motvla_export.json`` (what it was exported from: the
  stage, step, base source and hashes). :meth:`motvla.MoTVLA.from_pretrained` loads it strictly.
- Stage 2 (``ae_dp``) -> ``policy.json`` (the action expert's config, the scheduler, the normalisation statistics,
  the state keys, the task, ...), ``action_expert.safetensors`` (the EMA weights) and, unless the policy reasons
  with no backbone (``hde: none``), ``backbone/``: the stage-1 backbone it was trained on, exported as above.
  :meth:`motvla.inference.policy.Policy.from_checkpoint` loads the directory.

The output directory is replaced whole, never written into: the export is written beside it (a temporary directory
in the same parent) and swapped in, so no file of an earlier export survives (a stage-1 export over a stage-2 one
leaves no ``policy.json`` for ``chat`` or ``serve`` to read). Only an empty directory or an earlier export
(``policy.json`` or ``motvla_export.json``) is replaced; any other non-empty directory is refused, nothing written.

:func:`read_policy_dir` checks ``policy.json`` (:meth:`motvla.inference.spec.PolicySpec.from_dict`) and the weights' safetensors header
against it before anything is built or read: a malformed file is a :class:`motvla.model.weights.CheckpointError`
naming the file and the key.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

from motvla.core.errors import CheckpointError, ConfigError, MissingPathError
from motvla.core.files import replace_dir, temp_path, write_json_atomic
from motvla.inference.spec import PolicySpec

EXPORT_INFO = "motvla_export.json"
POLICY_CONFIG = "policy.json"
POLICY_WEIGHTS = "action_expert.safetensors"


def export(ckpt: str | os.PathLike, out: str | os.PathLike, merge_lora: bool = False) -> Path:
    """Writes ``out`` from the stage-1 or stage-2 checkpoint ``ckpt`` (file or sharded directory); returns ``out``."""
    from motvla.inference.checkpoints import read_checkpoint

    src, out = Path(ckpt), Path(out)
    if not src.exists():
        raise MissingPathError(
            f"no checkpoint at {src}; pass a stage checkpoint (runs/<stage>/checkpoints/last.ckpt: a file, or the "
            "directory DeepSpeed / FSDP2 write)."
        )
    if out.resolve() == src.resolve() or src.resolve() in out.resolve().parents:
        raise ConfigError(f"--out {out} must be outside the checkpoint {src}")
    if out.resolve() in src.resolve().parents:
        raise ConfigError(
            f"--out {out} holds the checkpoint {src}, and an export replaces its directory whole; pass another --out"
        )
    meta = read_checkpoint(src, weights=False).get("motvla") or {}
    stage = meta.get("stage")
    if stage == "de_sft":
        write_export_dir(out, "motvla export", lambda d: _export_stage1(src, d, merge_lora))
    elif stage == "ae_dp":
        write_export_dir(out, "motvla export", lambda d: _export_policy(src, d, meta, merge_lora))
    else:
        raise CheckpointError(
            f"{src} is not a motvla stage checkpoint (its 'motvla' section names stage {stage!r}, expected 'de_sft' "
            "or 'ae_dp'); pass a checkpoint written by `motvla fit --config stages/<stage>.yaml`."
        )
    return out


def _write_json(path: Path, obj: Any) -> None:
    write_json_atomic(path, obj, indent=2, default=str)


def _an_export(d: Path) -> bool:
    return any((d / f).is_file() for f in (POLICY_CONFIG, EXPORT_INFO))


def write_export_dir(out: str | os.PathLike, what: str, write: Callable[[Path], object]) -> Path:
    """Writes a whole export directory at ``out`` with ``write(tmp)`` (:func:`motvla.core.files.replace_dir`:
    built beside ``out``, swapped in, a failed ``write`` leaves ``out`` as it was). ``out`` may be missing, empty
    or an earlier export (``policy.json`` or ``motvla_export.json``: replaced whole, and said so on stdout); any
    other non-empty directory is refused before anything is written, since replacing it would delete files that
    are not an export's."""
    earlier = [f for f in (POLICY_CONFIG, EXPORT_INFO) if (Path(out) / f).is_file()]
    _, note = replace_dir(out, write, what, _an_export)
    if note.startswith("replaced"):
        print(f"[{what}] {Path(out).resolve()} held an earlier export ({', '.join(earlier)}): replaced it whole",
              flush=True)  # fmt: skip
    return Path(out).resolve()


def _export_stage1(src: Path, out: Path, merge_lora: bool) -> dict[str, Any]:
    from motvla.inference.checkpoints import load_stage1
    from motvla.model.loading import write_pretrained_unlocked

    model, meta = load_stage1(src)
    write_pretrained_unlocked(
        model, out, merge_lora
    )  # under the caller's lock (save_pretrained would take it again)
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
            raise CheckpointError(
                f"{src} records no stage-1 backbone; it cannot be exported with its reasoning"
            )
        backbone = Path(ref["path"])
        if not backbone.exists():
            raise MissingPathError(
                f"{src} was trained on the stage-1 checkpoint {backbone}, which is not there any more; the exported "
                "policy needs that backbone. Restore it (or export it from where it is: the path is recorded)."
            )
        (out / "backbone").mkdir(parents=True, exist_ok=True)
        info = _export_stage1(backbone, out / "backbone", merge_lora)
        if ref.get("trained_hash") and info["trained_hash"] != ref["trained_hash"]:
            raise CheckpointError(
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
    """Writes a live :class:`~motvla.inference.policy.Policy` as the directory ``motvla export`` writes from a checkpoint
    (``policy.json``, ``action_expert.safetensors``, the backbone under ``backbone/`` if it reasons), which
    ``Policy.from_checkpoint`` and ``motvla serve --checkpoint`` load without Lightning."""
    from safetensors.torch import save_file

    from motvla.inference.checkpoints import trained_fingerprint

    out = Path(out)
    p = policy
    config: dict[str, Any] = {"stage": "ae_dp", **p.spec.to_dict()}

    def write(d: Path) -> None:
        if p.spec.reasons:
            from motvla.model.loading import write_pretrained_unlocked

            (d / "backbone").mkdir(parents=True, exist_ok=True)
            write_pretrained_unlocked(p.backbone, d / "backbone", False)
            ref = p.spec.backbone.to_dict() if p.spec.backbone is not None else {}
            config["backbone"] = {**ref, "path": "backbone", "trained_hash": trained_fingerprint(p.backbone)}
        weights = {k: v.detach().contiguous().cpu() for k, v in p.expert.state_dict().items()}
        tmp = temp_path(d / POLICY_WEIGHTS)
        save_file(weights, str(tmp), metadata={"format": "pt"})
        os.replace(tmp, d / POLICY_WEIGHTS)
        _write_json(d / POLICY_CONFIG, config)

    write_export_dir(out, "motvla save_policy", write)
    return out


def read_policy_dir(path: Path) -> dict[str, Any]:
    """The stage-2 ``motvla`` section of an exported policy directory (``ema_state_dict`` from its safetensors).

    ``policy.json`` is checked key by key (:meth:`motvla.inference.spec.PolicySpec.from_dict`) and the safetensors header (its length, each
    tensor's dtype, shape and offsets within the file, :func:`motvla.model.weights.safetensors_shapes`) against the
    expert that file describes, built on the meta device, before any tensor is read or module built: the sizes a
    file declares allocate nothing until the weights agree with them. Then the weights are read and refused if
    they hold NaN or inf."""
    import torch
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    from motvla.model.action_expert import check_weights_match
    from motvla.model.weights import read_json, safetensors_shapes

    config, weights = path / POLICY_CONFIG, path / POLICY_WEIGHTS
    meta = read_json(config, "an exported policy directory has a policy.json")
    cfg = PolicySpec.from_dict(meta, str(config)).action_expert
    if meta["hde"] != "none":
        ref = meta.get("backbone")
        if not isinstance(ref, dict) or not isinstance(ref.get("path"), str):
            raise CheckpointError(
                f"{config}: backbone is {ref!r}; a policy that reasons (hde {meta['hde']!r}) records its backbone as "
                '{"path": "backbone", ...} (the directory inside the export). Export the policy again.'
            )
        rel = Path(ref["path"])
        if rel.is_absolute() or ".." in rel.parts or not rel.parts:
            raise CheckpointError(
                f"{config}: backbone.path is {ref['path']!r}, which leads out of the exported directory; an export "
                'holds its backbone inside it ("backbone"). Export the policy again.'
            )
        h = ref.get("trained_hash")
        if not isinstance(h, str) or len(h) != 64 or any(c not in "0123456789abcdef" for c in h):
            raise CheckpointError(
                f"{config}: backbone.trained_hash is {h!r}, not the sha256 of the backbone the policy was trained "
                "with; without it any backbone would be taken for the policy's. Export the policy again."
            )
    if not weights.is_file():
        raise MissingPathError(f"{path} has a {POLICY_CONFIG} but no {POLICY_WEIGHTS}; export it again")
    shapes = safetensors_shapes(weights)
    odd = sorted(k for k, (_, dtype) in shapes.items() if dtype not in ("F32", "F16", "BF16", "F64"))
    if odd:
        raise CheckpointError(
            f"{weights}: tensor(s) {odd[:4]} are not floating point ({shapes[odd[0]][1]}); an action expert's "
            "weights are. Export the policy again."
        )
    check_weights_match(cfg, {k: s for k, (s, _) in shapes.items()}, f"{config} and {weights}")
    try:
        state = load_file(str(weights))
    except (SafetensorError, OSError) as e:
        raise CheckpointError(f"{weights} cannot be read ({e}); export the policy again.") from e
    for k, v in state.items():
        bad = int((~torch.isfinite(v)).sum())
        if bad:
            raise CheckpointError(
                f"{weights}: tensor {k!r} holds {bad} NaN / inf value(s); every action would be NaN. The policy was "
                "saved from a diverged run: export an earlier checkpoint."
            )
    meta["ema_state_dict"] = state
    return meta
