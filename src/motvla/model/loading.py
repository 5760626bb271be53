"""Building and persisting MoTVLA: random presets, HF Qwen2/Qwen2.5 (+ SigLIP) directories, BAGEL checkpoints and
motvla's own ``save_pretrained`` directories. Key maps and safetensors IO are :mod:`motvla.model.weights`'s;
this module reads the configs (each base's defaults), builds the model and fills it."""

from __future__ import annotations

import copy
import dataclasses
import json
import os
import warnings
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch

from motvla.core.errors import ConfigError
from motvla.core.files import OutputLock, temp_path
from motvla.model import lora
from motvla.model import weights as W
from motvla.model.config import MoTVLAConfig, VisionConfig, preset
from motvla.model.prompting import load_tokenizer

if TYPE_CHECKING:
    from motvla.model.motvla import MoTVLA

FORMAT_VERSION = 1


def from_preset(cls: type[MoTVLA], name: str, tokenizer: Any = None, **overrides: Any) -> MoTVLA:
    """Random init of the named preset (see ``motvla.model.config.PRESETS``), expert mirrored."""
    model = cls(preset(name, **overrides), tokenizer=tokenizer)
    model.mirror_expert()
    return model


def save_pretrained(model: MoTVLA, path: str | os.PathLike, merge_lora: bool = False) -> Path:
    """Writes ``config.json``, ``model.safetensors`` and the tokenizer files to ``path`` (atomically per file).

    A model with LoRA adapters writes its base weights plus peft's adapter files (:mod:`motvla.model.lora`), or
    with ``merge_lora`` the adapters folded into a copy of the expert's weights (the model itself is unchanged).
    """
    path = Path(path)
    with OutputLock(path, what="save_pretrained"):  # two saves into one directory would mix their files
        write_pretrained_unlocked(model, path, merge_lora)
    return path


def write_pretrained_unlocked(model: MoTVLA, path: Path, merge_lora: bool) -> None:
    from safetensors.torch import save_file

    cfg = {"model_type": "motvla", "format_version": FORMAT_VERSION, **model.config.to_dict()}
    tmp = temp_path(path / "config.json")
    tmp.write_text(json.dumps(cfg, indent=2))
    for f in (lora.ADAPTER_CONFIG, lora.ADAPTER_WEIGHTS):  # a stale adapter must not attach to new weights
        (path / f).unlink(missing_ok=True)
    if lora.has_lora(model) and merge_lora:
        merged = copy.deepcopy(model)
        lora.merge_lora(merged)
        own = merged.state_to_save()
    elif lora.has_lora(model):
        own = lora.base_state(model.state_to_save())
        lora.save_adapter(model, path)
    else:
        own = model.state_to_save()
    state = {k: v.detach().contiguous().cpu() for k, v in own.items()}
    tmp_w = temp_path(path / "model.safetensors")
    save_file(state, str(tmp_w), metadata={"format": "pt", "motvla_format_version": str(FORMAT_VERSION)})
    model.tokenizer.save_pretrained(str(path))
    os.replace(tmp_w, path / "model.safetensors")
    os.replace(tmp, path / "config.json")


def from_pretrained(
    cls: type[MoTVLA], path: str | os.PathLike, merge_lora: bool = False, **overrides: Any
) -> MoTVLA:
    """Loads a directory written by :func:`save_pretrained` (strict: every key must match), with its LoRA
    adapters when it has peft's adapter files (folded into the weights with ``merge_lora``)."""
    return build(cls, plan_pretrained(path, merge_lora, **overrides))


def plan_pretrained(path: str | os.PathLike, merge_lora: bool = False, **overrides: Any) -> BuildPlan:
    """What :func:`from_pretrained` builds, as a :class:`BuildPlan`: nothing is read but the files' headers."""
    path = Path(path)
    cfg = W.read_json(path / "config.json", "not a motvla directory (save_pretrained writes config.json)")
    if cfg.get("model_type") != "motvla":
        hint = (
            " It looks like a Qwen2 checkpoint: use MoTVLA.from_generalist."
            if cfg.get("model_type") == "qwen2"
            else ""
        )
        raise W.CheckpointError(
            f"{path}/config.json has model_type={cfg.get('model_type')!r}, expected 'motvla'.{hint}"
        )
    version = cfg.pop("format_version", None)
    cfg.pop("model_type")
    if version != FORMAT_VERSION:
        raise W.CheckpointError(f"{path} has format_version={version}; this motvla reads {FORMAT_VERSION}.")
    config = MoTVLAConfig.from_dict(cfg).replace(**overrides)
    return BuildPlan(
        config,
        load_tokenizer(path),
        W.lazy_safetensors_dir(path),
        what=f"checkpoint {path}",
        own=None,
        mirror=False,
        lora_dir=path if (path / lora.ADAPTER_CONFIG).is_file() else None,
        merge_lora=merge_lora,
    )


def from_generalist(
    cls: type[MoTVLA],
    hf_dir: str | os.PathLike,
    vision_dir: str | os.PathLike | None = None,
    tokenizer_dir: str | os.PathLike | None = None,
    **overrides: Any,
) -> MoTVLA:
    """Builds the backbone from a local HF Qwen2/Qwen2.5 directory and mirrors the domain expert.

    Args:
        hf_dir: directory with ``config.json`` (model_type ``qwen2``), safetensors weights (single or
            sharded) and the tokenizer files.
        vision_dir: optional local SigLIP directory (``SiglipVisionModel`` or ``SiglipModel``). Its
            connector into the LLM is randomly initialised: train it in stage 1.
        tokenizer_dir: where the tokenizer is, if not in ``hf_dir``.
        **overrides: MoTVLAConfig fields (e.g. ``num_queries=16``, ``expert_qk_norm=True``).
    """
    return build(cls, plan_generalist(hf_dir, vision_dir, tokenizer_dir, **overrides))


def plan_generalist(
    hf_dir: str | os.PathLike,
    vision_dir: str | os.PathLike | None = None,
    tokenizer_dir: str | os.PathLike | None = None,
    **overrides: Any,
) -> BuildPlan:
    """What :func:`from_generalist` builds, as a :class:`BuildPlan`: nothing is read but the files' headers."""
    hf_dir = Path(hf_dir)
    if not hf_dir.is_dir():
        raise W.CheckpointError(
            f"{hf_dir} is not a directory; pass a local Qwen2/Qwen2.5 checkpoint directory."
        )
    hf = W.read_json(hf_dir / "config.json", "a Qwen2 checkpoint directory has a config.json")
    config = _config_from_qwen2(hf, hf_dir)
    vision = _vision_from_siglip(Path(vision_dir)) if vision_dir is not None else None
    tok_dir = Path(tokenizer_dir) if tokenizer_dir is not None else hf_dir
    if not any((tok_dir / f).is_file() for f in ("tokenizer.json", "vocab.json")):
        raise W.CheckpointError(
            f"no tokenizer files (tokenizer.json or vocab.json + merges.txt) in {tok_dir}; pass "
            "tokenizer_dir=<directory of the Qwen2 tokenizer>."
        )
    tokenizer = load_tokenizer(tok_dir)
    # The base's own chat template, when its tokenizer has one: the format it was tuned on.
    fmt = "chat_template" if getattr(tokenizer, "chat_template", None) else "chatml"
    config = config.replace(vision=vision, prompt_format=fmt).replace(**overrides)
    what = f"Qwen2 checkpoint {hf_dir}"
    sd = W.apply_key_map(W.lazy_safetensors_dir(hf_dir), W.qwen2_rules(), what=what)
    if config.tie_word_embeddings:
        sd.pop("lm_head.weight", None)
    connector_note = None
    if vision_dir is not None:
        d = Path(vision_dir)
        sd.update(W.apply_key_map(W.lazy_safetensors_dir(d), W.siglip_rules(), what=f"SigLIP checkpoint {d}"))
        connector_note = (
            "the vision connector is randomly initialised (a HF Qwen2 + SigLIP pair has none): add "
            "'connector' to the trainable parts of stage 1, or start from a BAGEL checkpoint."
        )
    return BuildPlan(config, tokenizer, sd, what, ("generalist", "vision"), True, note=connector_note)


def from_bagel(cls: type[MoTVLA], bagel_dir: str | os.PathLike, **overrides: Any) -> MoTVLA:
    """Builds the backbone from a BAGEL checkpoint directory and mirrors the domain expert.

    Reads what BAGEL's own loaders read (``llm_config.json``, ``vit_config.json``, ``ema.safetensors`` or
    ``model.safetensors``, the Qwen2 tokenizer files) and builds what they build: the language model with
    QK-norm and an untied output head whatever the config file says; the SigLIP tower with one layer fewer
    than ``vit_config.json`` names (BAGEL drops the last one), its learned position table and the
    connector's fixed 2-D table indexed in BAGEL's NaViT grid; the linear patch embedding turned into
    SigLIP's convolution. The prompt format is BAGEL's (``prompt_format='bagel'``). Images must be
    square at ``vision.image_size`` (default 378: what BAGEL's own resize makes of the paper's 384 px).
    The VAE and image-generation weights are dropped (see :func:`motvla.model.weights.bagel_rules`).

    Args:
        bagel_dir: the checkpoint directory (e.g. BAGEL-7B-MoT).
        **overrides: MoTVLAConfig fields (``num_queries=16``, ``vision={"image_size": 224}``, ...).
    """
    return build(cls, plan_bagel(bagel_dir, **overrides))


def plan_bagel(bagel_dir: str | os.PathLike, **overrides: Any) -> BuildPlan:
    """What :func:`from_bagel` builds, as a :class:`BuildPlan`: nothing is read but the files' headers."""
    d = Path(bagel_dir)
    if not d.is_dir():
        raise W.CheckpointError(f"{d} is not a directory; pass a local BAGEL checkpoint directory.")
    llm = W.read_json(d / "llm_config.json", "a BAGEL checkpoint directory has llm_config.json")
    config = _config_from_bagel(llm, d)
    vit = W.read_json(d / "vit_config.json", "a BAGEL checkpoint directory has vit_config.json")
    weights_file = "ema.safetensors" if (d / "ema.safetensors").is_file() else "model.safetensors"
    raw = W.lazy_safetensors_dir(d, weights_file)
    vision = _vision_from_bagel(vit, raw, d)
    config = config.replace(vision=vision, prompt_format="bagel").replace(**overrides)
    what = f"BAGEL checkpoint {d}"
    sd = W.apply_key_map(raw, W.bagel_rules(), W.bagel_transforms(vision.patch_size), what=what)
    if config.tie_word_embeddings:
        sd.pop("lm_head.weight", None)
    return BuildPlan(config, load_tokenizer(d), sd, what, ("generalist", "vision", "connector"), True)


def _config_from_qwen2(hf: dict, where: Path, allow_qk_norm: bool = False) -> MoTVLAConfig:
    mt = hf.get("model_type")
    if mt != "qwen2":
        raise W.CheckpointError(
            f"{where} is not a Qwen2/Qwen2.5 checkpoint: its config.json has model_type={mt!r} (expected 'qwen2')."
        )
    if hf.get("use_sliding_window"):
        raise W.CheckpointError(
            f"{where} enables sliding-window attention, which MoTVLA's global attention does not support; set "
            "use_sliding_window=false in its config.json (Qwen2.5 checkpoints ship with it off)."
        )
    rope = hf.get("rope_parameters") or hf.get("rope_scaling") or {}
    rope_type = rope.get("rope_type", rope.get("type", "default"))
    if rope_type not in ("default", None):
        raise W.CheckpointError(
            f"{where} uses RoPE scaling {rope_type!r}; only the default RoPE is supported."
        )
    # transformers' Qwen2Config default (and BAGEL's) when the file names none
    theta = rope.get("rope_theta", hf.get("rope_theta", 10000.0))
    qk = bool(hf.get("qk_norm", False))
    if qk and not allow_qk_norm:
        raise W.CheckpointError(
            f"{where} sets qk_norm, which HF Qwen2 has not; load BAGEL checkpoints with from_bagel."
        )
    keys = (
        "vocab_size",
        "hidden_size",
        "intermediate_size",
        "num_hidden_layers",
        "num_attention_heads",
        "num_key_value_heads",
        "max_position_embeddings",
        "rms_norm_eps",
        "hidden_act",
    )
    missing = [k for k in keys if k not in hf]
    if missing:
        raise W.CheckpointError(f"{where}: config.json lacks {missing}.")
    return MoTVLAConfig(
        **{k: hf[k] for k in keys},
        head_dim=hf.get("head_dim"),
        rope_theta=float(theta),
        tie_word_embeddings=bool(hf.get("tie_word_embeddings", False)),
        generalist_qk_norm=qk,
        vision=None,
    )


# BAGEL's Qwen2Config defaults (modeling/bagel/qwen2_navit.py), for the fields its llm_config.json may leave out.
_BAGEL_LLM_DEFAULTS = {
    "vocab_size": 151936,
    "max_position_embeddings": 32768,
    "rms_norm_eps": 1e-6,
    "hidden_act": "silu",
    "rope_theta": 10000.0,
}
_BAGEL_IMAGE_SIZE = 378
"""Default input resolution of a BAGEL base: the paper's 384 px as BAGEL's resize makes it (a multiple of 14)."""


def _config_from_bagel(llm: dict, where: Path) -> MoTVLAConfig:
    """MoTVLAConfig of BAGEL's language model, as its loaders configure it: QK-norm on and the embeddings untied
    whatever the file says (BAGEL's app and training script force both), BAGEL's defaults for missing fields."""
    for key, forced in (("qk_norm", True), ("tie_word_embeddings", False)):
        if key in llm and bool(llm[key]) != forced:
            warnings.warn(
                f"{where}/llm_config.json sets {key}={llm[key]}, which BAGEL's loaders override with {forced}; "
                f"loading with {key}={forced}, as BAGEL does.",
                stacklevel=3,
            )
    filled = {**_BAGEL_LLM_DEFAULTS, **llm, "qk_norm": True, "tie_word_embeddings": False}
    filled.setdefault("model_type", "qwen2")
    return _config_from_qwen2(filled, where, allow_qk_norm=True)


def _vision_from_bagel(vit: dict, raw: dict[str, W.LazyTensor], where: Path) -> VisionConfig:
    """The vision tower BAGEL builds from ``vit_config.json``: one layer fewer (its loaders use
    ``num_hidden_layers - 1``, its training script ``+ 1 + vit_select_layer`` with -2), learned positions
    (``rope=False``) in the grid of its ``vit_pos_embed`` table."""
    base = _vision_config_from_dict(vit)
    if vit.get("rope"):
        raise W.CheckpointError(
            f"{where}/vit_config.json sets rope=true (2-D RoPE in the ViT), which BAGEL's released models and "
            "loaders do not use and motvla does not implement."
        )
    n_layers = base.num_hidden_layers - 1
    prefix = "vit_model.vision_model.encoder.layers."
    held = {int(k[len(prefix) :].split(".")[0]) for k in raw if k.startswith(prefix)}
    if held and max(held) + 1 != n_layers:
        raise W.CheckpointError(
            f"{where} holds {max(held) + 1} ViT layers, but BAGEL builds {n_layers} from vit_config.json "
            f"(num_hidden_layers={base.num_hidden_layers} minus the last, which BAGEL does not use); set "
            f"num_hidden_layers={max(held) + 2} in vit_config.json if this checkpoint was written that way."
        )
    table = raw.get("vit_pos_embed.pos_embed")
    if table is None:
        raise W.CheckpointError(
            f"{where} has no vit_pos_embed.pos_embed: not a BAGEL checkpoint with visual understanding."
        )
    grid = round(table.shape[0] ** 0.5)
    if grid * grid != table.shape[0]:
        raise W.CheckpointError(f"vit_pos_embed.pos_embed has {table.shape[0]} rows, not a square grid.")
    size = min(_BAGEL_IMAGE_SIZE // base.patch_size, grid) * base.patch_size
    return dataclasses.replace(base, num_hidden_layers=n_layers, pos_embed_grid=grid, image_size=size)


def _vision_config_from_dict(v: dict) -> VisionConfig:
    if v.get("model_type") == "siglip" and "vision_config" in v:
        v = v["vision_config"]
    mt = v.get("model_type", "siglip_vision_model")
    if mt not in ("siglip_vision_model", "siglip"):
        raise W.CheckpointError(f"vision config has model_type={mt!r}; expected a SigLIP vision model.")
    from transformers import SiglipVisionConfig

    base = SiglipVisionConfig()  # missing fields take transformers' (and BAGEL's) SigLIP defaults
    return VisionConfig(
        image_size=v.get("image_size", base.image_size),
        patch_size=v.get("patch_size", base.patch_size),
        hidden_size=v.get("hidden_size", base.hidden_size),
        intermediate_size=v.get("intermediate_size", base.intermediate_size),
        num_hidden_layers=v.get("num_hidden_layers", base.num_hidden_layers),
        num_attention_heads=v.get("num_attention_heads", base.num_attention_heads),
        layer_norm_eps=v.get("layer_norm_eps", base.layer_norm_eps),
        hidden_act=v.get("hidden_act", base.hidden_act),
    )


def _vision_from_siglip(d: Path) -> VisionConfig:
    if not d.is_dir():
        raise W.CheckpointError(f"{d} is not a directory; pass a local SigLIP checkpoint directory.")
    return _vision_config_from_dict(W.read_json(d / "config.json", "a SigLIP directory has a config.json"))


# ---------------------------------------------------------------------------------------------- building a plan


@dataclasses.dataclass
class BuildPlan:
    """A backbone to build and the weights to fill it with, before anything is read: the config, the tokenizer,
    ``weights`` (MoTVLA parameter name -> tensor, or :class:`motvla.model.weights.LazyTensor` read when loaded),
    and how they fill the model. :func:`build` makes it whole on this process or (with ``shard``) directly into
    each process's shards."""

    config: MoTVLAConfig
    tokenizer: Any
    weights: dict[str, Any]
    what: str
    own: tuple[str, ...] | None
    """Parameter groups the weights must fill completely; None: every tensor of the model (strict)."""
    mirror: bool
    """Mirror the domain expert from the generalist after loading."""
    lora_dir: Path | None = None
    merge_lora: bool = False
    note: str | None = None
    """A warning to give once the model is built (what the files leave randomly initialised)."""


def build(cls: type[MoTVLA], plan: BuildPlan, sharding: Any = None) -> MoTVLA:
    """Builds ``plan``: whole on this process, or, with ``sharding``, never whole on any.

    Without ``sharding``: the model is built and initialised, then filled from the weights (read all at once),
    the expert mirrored. With ``sharding`` (:class:`motvla.train.strategies.FSDP2Build` or
    :class:`motvla.train.strategies.Zero3Build`): the model is built inside ``sharding.context()`` (parameters on the
    meta device, or partitioned as they are made by ``deepspeed.zero.Init``), ``sharding.place`` makes each
    process's part real, and the weight files are read one tensor at a time, each process writing only its part
    (``sharding.write``); the expert is mirrored part by part. The parameters the files do not hold (queries, the
    state token, a connector a Qwen2 + SigLIP pair has none of, an expert QK-norm the generalist lacks) are drawn
    per name (:meth:`motvla.model.backbone.MoTBackbone.init_tensor`) from the seed of torch's default generator,
    in both ways, so the two give the same model."""
    if sharding is not None and plan.lora_dir is not None:
        raise ConfigError(
            f"{plan.what} has LoRA adapters, which are attached to a whole model: build it without sharding (or "
            "export it with the adapters merged: save_pretrained(merge_lora=True))."
        )
    seed = torch.initial_seed()
    if sharding is None:
        check_plan(cls, plan)  # a config declaring huge widths is named, not allocated before the comparison
        model = cls(plan.config, tokenizer=plan.tokenizer)
    else:
        with sharding.context():
            model = cls(plan.config, tokenizer=plan.tokenizer)
    loaded, mirrored, unloaded = _fill_sets(model, plan)
    if sharding is None:
        model.load_state_dict(W.materialize(plan.weights), strict=False)
        if plan.mirror:
            model.mirror_expert()
        with torch.no_grad():
            for name in unloaded:
                model.get_parameter(name).copy_(model.init_tensor(name, seed))
    else:
        _fill_parts(model, plan, sharding, loaded, mirrored, unloaded, seed)
        if hasattr(sharding, "built"):  # a build that keeps what each tensor was filled from (DeviceBuild)
            sharding.built(model, plan, seed, mirrored, unloaded)
    if plan.lora_dir is not None:
        lora.load_adapter(model, plan.lora_dir)
        if plan.merge_lora:
            lora.merge_lora(model)
    if plan.note:
        warnings.warn(plan.note, stacklevel=3)
    return model


def check_plan(cls: type[MoTVLA], plan: BuildPlan) -> None:
    """Raises :class:`~motvla.model.weights.CheckpointError` unless the weights ``plan`` reads fit the model its
    config describes, key for key and shape for shape, checked on the meta device: nothing is allocated, so the
    sizes a ``config.json`` declares are compared with the files' headers before a build would allocate them."""
    from transformers.utils import logging as hf_logging

    level = hf_logging.get_verbosity()
    hf_logging.set_verbosity_error()  # the real build says what transformers has to say about the config, once
    try:
        with torch.device("meta"):
            model = cls(plan.config, tokenizer=plan.tokenizer)
    finally:
        hf_logging.set_verbosity(level)
    _fill_sets(model, plan)


def _fill_sets(model: MoTVLA, plan: BuildPlan) -> tuple[list[str], list[str], list[str]]:
    """Checks ``plan.weights`` against the model's keys and shapes (nothing read) and splits the model's
    parameters into loaded, mirrored (the expert's copies of loaded generalist weights) and unloaded."""
    params = dict(model.named_parameters(remove_duplicate=False))
    buffers = dict(model.named_buffers())

    def stand_in(name):  # the whole shape: a ZeRO-3 partition's tensor is empty, its ds_shape the whole one
        t = params.get(name, buffers.get(name))
        return torch.empty(tuple(getattr(t, "ds_shape", t.shape)), device="meta")

    state = {k: stand_in(k) for k in model.state_to_save()}
    if plan.own is None:
        W.check_keys(plan.weights, state, what=plan.what)
    else:
        groups = model.parameter_groups()
        needed = {n for g in plan.own for n in groups[g]}
        W.check_keys(plan.weights, {k: v for k, v in state.items() if k in needed}, what=plan.what)
    loaded = sorted(plan.weights)
    mirrored = []
    if plan.mirror:
        for name, _ in model.named_parameters():
            src = mirror_source(name)
            if src is not None and src in plan.weights and src in params:
                mirrored.append(name)
    done = {*loaded, *mirrored}
    unloaded = [n for n, _ in model.named_parameters() if n not in done]
    return loaded, mirrored, unloaded


def mirror_source(name: str) -> str | None:
    """The generalist parameter :meth:`motvla.model.backbone.MoTBackbone.mirror_expert` copies into ``name`` (None:
    not an expert parameter)."""
    if name == "expert_norm.weight":
        return "norm.weight"
    if name.startswith("layers.") and ".exp." in name:
        return name.replace(".exp.", ".gen.", 1)
    return None


@contextmanager
def params_on_meta():
    """Modules built inside make their parameters on the meta device (nothing allocated) and their buffers for
    real: RoPE's frequencies and position ids are computed, not loaded, and must survive the meta build."""
    register = torch.nn.Module.register_parameter

    def on_meta(module, name, param):
        if param is not None and not param.is_meta:
            param = torch.nn.Parameter(param.to("meta"), requires_grad=param.requires_grad)
        register(module, name, param)

    torch.nn.Module.register_parameter = on_meta
    try:
        yield
    finally:
        torch.nn.Module.register_parameter = register


def _fill_parts(model, plan, sharding, loaded, mirrored, unloaded, seed) -> None:
    sharding.place(model)
    params = dict(model.named_parameters())
    with torch.no_grad():
        for n, b in model.named_buffers():  # the file's (the state token's scaling); the rest were computed
            if n in plan.weights:
                b.copy_(plan.weights[n].load())
        for name in loaded:
            if name in params:
                sharding.write(params[name], plan.weights[name])
        for name in unloaded:
            sharding.write(params[name], model.init_tensor(name, seed))
        for name in mirrored:
            sharding.local(params[name]).copy_(sharding.local(params[mirror_source(name)]))
