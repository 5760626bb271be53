"""LoRA adapters (peft) on the domain expert: injection, merging, and peft's own adapter files.

A model with adapters saves as a base directory (``model.safetensors`` with the plain parameter names) plus
peft's adapter files beside it (``adapter_config.json``, ``adapter_model.safetensors`` with
``base_model.model.<module>.lora_{A,B}.weight`` keys), so ``peft.PeftModel.from_pretrained(base, dir)`` reads
them too; or, merged, as a plain directory with the adapters folded into the expert's weights.
"""

from __future__ import annotations

import os
from pathlib import Path

import torch
from torch import nn

from motvla.core.files import temp_path

LORA_TARGETS = r".*\.exp\.(self_attn\.[qkvo]_proj|mlp\.(gate|up|down)_proj)"
"""The expert's linear layers that stage 1's LoRA adapters wrap (peft ``target_modules``)."""
ADAPTER_CONFIG = "adapter_config.json"
ADAPTER_WEIGHTS = "adapter_model.safetensors"
_PEFT_PREFIX = "base_model.model."  # what peft.PeftModel puts before module paths in adapter files


def add_lora(model: nn.Module, rank: int, alpha: int, target_modules: str = LORA_TARGETS) -> None:
    """Injects LoRA adapters (peft ``inject_adapter_in_model``, adapter ``default``) into ``target_modules``."""
    from peft import LoraConfig

    _inject(model, LoraConfig(r=rank, lora_alpha=alpha, target_modules=target_modules, lora_dropout=0.0))


def _inject(model: nn.Module, config) -> None:
    from peft import inject_adapter_in_model

    inject_adapter_in_model(config, model)


def has_lora(model: nn.Module) -> bool:
    return bool(getattr(model, "peft_config", None))


def _lora_layers(model: nn.Module) -> list[tuple[str, nn.Module]]:
    from peft.tuners.lora import LoraLayer

    return [(n, m) for n, m in model.named_modules() if isinstance(m, LoraLayer)]


def base_state(state: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """``state`` with the adapters left out and the wrapped layers under their plain names."""
    out = {}
    for k, v in state.items():
        if ".lora_" in k:
            continue
        out[k.replace(".base_layer.", ".")] = v
    return out


def save_adapter(model: nn.Module, path: str | os.PathLike) -> None:
    """Writes peft's adapter files of ``model`` into ``path``."""
    from peft import get_peft_model_state_dict
    from safetensors.torch import save_file

    path = Path(path)
    sd = {
        _PEFT_PREFIX + k: v.detach().contiguous().cpu() for k, v in get_peft_model_state_dict(model).items()
    }
    tmp = temp_path(path / ADAPTER_WEIGHTS)
    save_file(sd, str(tmp), metadata={"format": "pt"})
    model.peft_config["default"].save_pretrained(str(path))
    os.replace(tmp, path / ADAPTER_WEIGHTS)


def load_adapter(model: nn.Module, path: str | os.PathLike) -> None:
    """Injects the adapters described by ``path``'s peft files into ``model`` and loads their weights; every
    adapter tensor must land (a missing or unexpected one raises with its name)."""
    from peft import LoraConfig, set_peft_model_state_dict
    from safetensors.torch import load_file

    from motvla.model.weights import CheckpointError

    path = Path(path)
    config = LoraConfig.from_pretrained(str(path))
    _inject(model, config)
    sd = {k.removeprefix(_PEFT_PREFIX): v for k, v in load_file(str(path / ADAPTER_WEIGHTS)).items()}
    want = {k.replace(".default.", ".") for k, _ in model.named_parameters() if ".lora_" in k}
    if set(sd) != want:
        missing, extra = sorted(want - set(sd)), sorted(set(sd) - want)
        raise CheckpointError(
            f"the adapter in {path} does not fit the model: missing {missing[:4]}, unexpected {extra[:4]} (another "
            "target_modules or another architecture)."
        )
    set_peft_model_state_dict(model, sd)  # the key sets were compared above


@torch.no_grad()
def merge_lora(model: nn.Module) -> None:
    """Folds every adapter into its base layer and puts the base layer back in its place (no peft left)."""
    for name, layer in _lora_layers(model):
        layer.merge()
        parent_name, _, child = name.rpartition(".")
        parent = model.get_submodule(parent_name) if parent_name else model
        setattr(parent, child, layer.get_base_layer())
    if hasattr(model, "peft_config"):
        del model.peft_config
