"""``motvla plan``: per-GPU memory of a stage under each strategy, before anything is launched.

The model is built on the meta device from the stage file (no memory, seconds even for the 14B preset), its
parameters counted as the stage counts them (the trainable set of ``configure_model``: the frozen generalist
is weights only, with no gradient and no optimizer state), and the bytes per GPU laid out per strategy:

============================ ============== ============== ==================== =====================
strategy                     parameters     gradients      optimizer (AdamW)    notes
============================ ============== ============== ==================== =====================
ddp                          P * w          T * w          T * 8                every GPU holds all
deepspeed_zero2              P * w          T * w / N      T * (8 + m) / N      m = 4: fp32 master
deepspeed_zero3              P * w / N      T * w / N      T * (8 + m) / N      copy when w = 2
deepspeed_zero3_offload      (CPU)          T * w / N      (CPU)                GPU: working set only
fsdp2                        P * w / N      T * w / N      T * 8 / N            fp32 sharded params
============================ ============== ============== ==================== =====================

``P`` all parameters, ``T`` the trainable ones, ``N`` GPUs in all (nodes x GPUs per node), ``w`` bytes per
weight: 4 under ``32-true`` and ``bf16-mixed`` with Lightning's strategies (autocast keeps fp32 weights), 2
under DeepSpeed's bf16 (it casts the module and keeps an fp32 master copy of the trainable weights in its
optimizer) and under ``bf16-true``. Activations are an estimate for one micro-batch at the data's
``batch_size`` and ``max_tokens`` (Korthikanti et al.'s per-layer ``s*b*h*(34 + 5*a*s/h)`` bytes at 16 bits
for what trains; the frozen prefix under ``no_grad`` keeps only its K/V, which the expert's attention reads),
with and without activation checkpointing. A verdict compares the total with ``--gpu-memory`` less 10% (CUDA
context, fragmentation) and says what to change.

Stage 2 (``ae_dp``): the action expert is built on the meta device with its sizes from the episodes' manifest
(or PickCube's when the episodes are not written yet) and h^DE's width from the stage-1 backbone; its activations
are measured, not estimated: one training forward on meta tensors, adding up what autograd saves. With
``hde: cache`` (the scale path) the backbone is not in the training loop and costs nothing here.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from motvla.core.errors import ConfigError, MissingPathError

STRATEGIES = ("ddp", "deepspeed_zero2", "deepspeed_zero3", "deepspeed_zero3_offload", "fsdp2")
GiB = 1024**3


@dataclass
class ModelCount:
    """What the stage trains, counted on the meta device."""

    total: int
    trainable: int
    hidden: int
    layers: int
    heads: int
    kv_dim: int
    queries: int
    trains_generalist: bool
    # measured activation bytes (without, with checkpointing) where the model is not a MoT backbone (stage 2)
    measured_activations: tuple[int, int] | None = None


@dataclass
class PerGPU:
    params: int
    grads: int
    optimizer: int
    activations: int
    activations_checkpointed: int
    master: int = 0  # of ``optimizer``: DeepSpeed's fp32 copy of the trainable weights under a 16-bit model

    @property
    def total(self) -> int:
        return self.params + self.grads + self.optimizer + self.activations


def parse_bytes(text: str) -> int:
    """``80GB``, ``80GiB``, ``141g``, ``24000MB`` -> bytes (GB read as GiB: what nvidia-smi reports)."""
    m = re.fullmatch(r"\s*([0-9.]+)\s*([kmgt]?)(i?b)?\s*", str(text).lower())
    if not m:
        raise ConfigError(f"--gpu-memory {text!r}: give a size such as 80GB or 141GiB")
    return int(float(m.group(1)) * 1024 ** "_kmgt".index(m.group(2) or "_"))


def load_stage(configs: list[str]) -> dict[str, Any]:
    """The stage files and fragments merged in order, as LightningCLI merges them (later keys win, lists of
    callbacks do not matter here)."""
    import yaml

    if not configs:
        raise ConfigError(
            "give the stage file: motvla plan --config stages/de_sft.yaml [--config <strategy>]"
        )
    merged: dict[str, Any] = {}

    def merge(a: dict, b: dict) -> dict:
        for k, v in b.items():
            a[k] = merge(dict(a.get(k) or {}), v) if isinstance(v, dict) and isinstance(a.get(k), dict) else v
        return a

    for c in configs:
        p = Path(c)
        if not p.is_file():
            raise MissingPathError(f"no config file at {p}")
        merge(merged, yaml.safe_load(p.read_text()) or {})
    return merged


# What stage 2's data gives the action expert when the episodes are not there to read (PickCube-v1 as
# `motvla data default` writes it: pd_ee_delta_pose actions, the Panda's 25-wide robot state, 64 px frames)
STAGE2_DATA_DEFAULTS = {"action_dim": 7, "state_dim": 25, "image_size": 64}


def count_stage2(
    model_args: dict[str, Any], data_args: dict[str, Any], backbone: ModelCount | None, batch: int
) -> tuple[ModelCount, dict[str, Any]]:
    """The action expert of ``model_args`` (ActionExpertDP's arguments) built on the meta device, its sizes from the
    data's manifest when the episodes are there (else :data:`STAGE2_DATA_DEFAULTS`) and h^DE's from ``backbone``;
    its activations measured by running one training forward on meta tensors and adding up what autograd saves.
    With ``hde: online`` the frozen backbone's weights count as parameters. Returns the count and the sizes used."""
    import torch

    from motvla.model.action_expert import ActionExpert, ActionExpertConfig

    dims = dict(STAGE2_DATA_DEFAULTS, source="assumed (no episodes at data.train)")
    train = data_args.get("train")
    if train and (Path(str(train)) / "manifest.json").is_file():
        manifest = json.loads((Path(str(train)) / "manifest.json").read_text())
        stats = manifest.get("stats") or {}
        keys = data_args.get("state_keys") or ["state"]
        if "actions" in stats and all(k in stats for k in keys):
            dims = {
                "action_dim": len(stats["actions"]["min"]),
                "state_dim": sum(len(stats[k]["min"]) for k in keys),
                "image_size": manifest.get("image_size", 64),
                "source": f"{train}/manifest.json",
            }
    hde = model_args.get("hde", "online")
    overrides = dict(model_args.get("expert") or {})
    use_images = overrides.pop("use_images", True)
    cfg = ActionExpertConfig.from_dict({
        "action_dim": dims["action_dim"], "state_dim": dims["state_dim"], "image_size": dims["image_size"],
        "action_horizon": int(data_args.get("action_horizon", 16)), "obs_horizon": int(data_args.get("obs_horizon", 5)),
        "hde_dim": None if hde == "none" or backbone is None else backbone.hidden,
        "num_queries": backbone.queries if backbone is not None else 16, "use_images": use_images, **overrides,
    })  # fmt: skip
    with torch.device("meta"):
        expert = ActionExpert(cfg)
        B, c = batch, cfg
        obs = {
            "state": torch.zeros(B, c.obs_horizon, c.state_dim),
            "rgb": torch.zeros(B, c.obs_horizon, c.image_size, c.image_size, 3, dtype=torch.uint8) if use_images else None,
            "hde": torch.zeros(B, c.num_queries, c.hde_dim) if c.hde_dim else None,
            "hde_mask": torch.ones(B, c.num_queries, dtype=torch.bool) if c.hde_dim else None,
        }  # fmt: skip
        saved = [0]

        def pack(t):
            saved[0] += t.numel() * t.element_size()
            return t

        with torch.autograd.graph.saved_tensors_hooks(pack, lambda t: t):
            expert(torch.zeros(B, c.action_horizon, c.action_dim), torch.zeros(B, dtype=torch.long), **obs)
    n = sum(p.numel() for p in expert.parameters())
    frozen = backbone.total if (hde == "online" and backbone is not None) else 0
    # 16-bit activations under bf16 autocast: half of the fp32 bytes measured; no checkpointing in stage 2
    act = saved[0] // 2
    count = ModelCount(
        total=n + frozen, trainable=n, hidden=cfg.width, layers=cfg.depth, heads=cfg.heads, kv_dim=cfg.width,
        queries=0, trains_generalist=False, measured_activations=(act, act),
    )  # fmt: skip
    return count, {**dims, "hde": hde, "hde_dim": cfg.hde_dim}


def count_stage1(model_args: dict[str, Any]) -> ModelCount:
    """Builds the stage-1 backbone of ``model_args`` (DomainExpertSFT's arguments) on the meta device and counts
    its parameters and the trainable set, as the stage's ``configure_model`` chooses it."""
    import torch

    from motvla.inference.checkpoints import build_stage1_backbone
    from motvla.train.de_sft import DEFAULT_TRAINABLE
    from motvla.train.freezing import set_trainable

    hp = {"preset": "debug", "variant": "expert", "lora_rank": 0, "lora_alpha": 16, **model_args}
    if any(hp.get(k) for k in ("generalist_dir", "bagel_dir", "init_dir")):
        raise ConfigError(
            "motvla plan builds presets on the meta device; for a model directory, plan with the preset of the same "
            "shapes: --preset 7b (Qwen2.5-7B / BAGEL-7B-MoT), 0.5b (Qwen2.5-0.5B)"
        )
    with torch.device("meta"):
        model = build_stage1_backbone(hp)
    trainable = list(hp.get("trainable") or DEFAULT_TRAINABLE[hp["variant"]])
    if not hp.get("trainable") and model.state_encoder is not None:
        trainable.append("state")
    if hp["lora_rank"] > 0:
        trainable = [*(t for t in trainable if t != "expert"), "*lora_A*", "*lora_B*", "expert_norm.weight"]
    names = set(set_trainable(model, trainable))
    params = dict(model.named_parameters())
    c = model.config
    head_dim = c.hidden_size // c.num_attention_heads
    return ModelCount(
        total=sum(p.numel() for p in params.values()),
        trainable=sum(params[n].numel() for n in names),
        hidden=c.hidden_size,
        layers=c.num_hidden_layers,
        heads=c.num_attention_heads,
        kv_dim=c.num_key_value_heads * head_dim,
        queries=c.num_queries,
        trains_generalist=any(".gen." in n for n in names),
    )


def activations(m: ModelCount, batch: int, seq: int) -> tuple[int, int]:
    """(bytes without, with activation checkpointing) of one micro-batch's training activations (16-bit)."""
    if m.measured_activations is not None:
        return m.measured_activations

    def layers_full(s: int) -> int:  # Korthikanti et al., bytes per layer at 16 bits, times the layers
        return int(s * batch * m.hidden * (34 + 5 * m.heads * s / m.hidden)) * m.layers

    kv = 2 * m.layers * batch * seq * m.kv_dim * 2  # the prefix's K/V (the expert attends to it)
    q = m.queries + 1
    if m.trains_generalist:
        full = layers_full(seq) + layers_full(q) + kv
        ckpt = 2 * m.layers * batch * (seq + q) * m.hidden * 2 + layers_full(seq) // m.layers + kv
    else:
        full = layers_full(q) + kv
        ckpt = 2 * m.layers * batch * q * m.hidden * 2 + layers_full(q) // m.layers + kv
    return full, ckpt


def per_gpu(m: ModelCount, strategy: str, n: int, precision: str, batch: int, seq: int) -> PerGPU:
    """Bytes on one GPU of ``n`` for ``strategy`` (see the module docstring's table)."""
    deepspeed = strategy.startswith("deepspeed")
    half = precision.startswith("16") or precision.startswith("bf16")
    w = 2 if (deepspeed and half) or precision in ("bf16-true", "16-true") else 4
    master = 4 if deepspeed and w == 2 else 0
    P, T = m.total, m.trainable
    act, act_ckpt = activations(m, batch, seq)
    if strategy == "ddp":
        return PerGPU(P * w, T * w, T * 8, act, act_ckpt)
    if strategy == "deepspeed_zero2":
        return PerGPU(P * w, T * w // n, T * (8 + master) // n, act, act_ckpt, T * master // n)
    if strategy == "deepspeed_zero3":
        return PerGPU(P * w // n, T * w // n, T * (8 + master) // n, act, act_ckpt, T * master // n)
    if strategy == "deepspeed_zero3_offload":
        # parameters and optimizer in CPU memory; on the GPU the gathered layer (prefetch) and the gradients
        largest_layer = (P - T) // max(1, m.layers) if m.layers else 0
        return PerGPU(2 * largest_layer * w, T * w // n, 0, act, act_ckpt)
    if strategy == "fsdp2":
        return PerGPU(P * w // n, T * w // n, T * 8 // n, act, act_ckpt)
    raise ConfigError(f"unknown strategy {strategy!r}; one of {', '.join(STRATEGIES)}")


def _with_preset(args: dict[str, Any], preset: str | None) -> dict[str, Any]:
    """Stage-1 arguments counted as ``preset`` instead of their model directories (planning before the weights
    are on disk: ``7b`` has the shapes of Qwen2.5-7B / BAGEL-7B-MoT, ``0.5b`` those of Qwen2.5-0.5B)."""
    if preset is None:
        return args
    return {
        **args,
        "preset": preset,
        "generalist_dir": None,
        "vision_dir": None,
        "bagel_dir": None,
        "init_dir": None,
    }


def stage2_backbone(args: dict[str, Any], preset: str | None) -> ModelCount | None:
    """The stage-1 backbone stage 2 reasons with: ``preset``'s, else the recorded one of the stage-1 checkpoint
    when it is there, else None (the h^DE width unknown: give --preset)."""
    if args.get("hde") == "none":
        return None
    if preset is not None:
        return count_stage1({"preset": preset})
    ckpt = args.get("backbone_ckpt")
    if ckpt and Path(str(ckpt)).exists():
        from motvla.inference.checkpoints import read_checkpoint

        hp = read_checkpoint(ckpt, weights=False)["hyper_parameters"]
        return count_stage1(
            {k: v for k, v in hp.items() if k in ("preset", "model_overrides", "variant", "trainable")}
        )
    raise ConfigError(
        f"stage 2's h^DE width comes from its stage-1 backbone ({ckpt}), which is not there yet; plan with the "
        "backbone's preset: --preset 7b (MoTVLA-14B), 0.5b or debug"
    )


def plan(
    configs: list[str],
    gpus: int = 8,
    nodes: int = 1,
    gpu_memory: str = "80GB",
    as_json: bool = False,
    preset: str | None = None,
) -> dict[str, dict[str, int]]:
    """The plan of the stage in ``configs`` on ``nodes`` x ``gpus``: printed as a table with a verdict per
    strategy, or as one JSON object ``{strategy: {params, grads, optimizer, activations, total}}`` in bytes."""
    if gpus < 1 or nodes < 1:
        raise ConfigError(f"--gpus and --nodes must be >= 1, got {gpus} and {nodes}")
    if gpus > MAX_GPUS_PER_NODE or gpus * nodes > MAX_GPUS:
        raise ConfigError(
            f"--gpus {gpus} x --nodes {nodes}: more than {MAX_GPUS_PER_NODE} GPUs per node or {MAX_GPUS:,} in all is "
            "not a cluster a stage runs on (a typo?); --gpus is GPUs per node, --nodes the number of nodes"
        )
    cfg = load_stage(configs)
    chosen = named_strategy((cfg.get("trainer") or {}).get("strategy"), configs)
    model = cfg.get("model") or {}
    data = (cfg.get("data") or {}).get("init_args") or {}
    trainer = cfg.get("trainer") or {}
    batch, seq = int(data.get("batch_size", 8)), int(data.get("max_tokens", 512))
    kind = str(model.get("class_path", ""))
    note = ""
    if kind.endswith("DomainExpertSFT"):
        m = count_stage1(_with_preset(dict(model.get("init_args") or {}), preset))
    elif kind.endswith("ActionExpertDP"):
        args = dict(model.get("init_args") or {})
        backbone = stage2_backbone(args, preset)
        m, dims = count_stage2(args, data, backbone, batch)
        seq = int(data.get("action_horizon", 16))
        note = (
            f"; action expert {dims['action_dim']}-d actions, {dims['state_dim']}-d state, "
            f"{dims['image_size']} px ({dims['source']}), h^DE {dims['hde']} ({dims['hde_dim']}-wide)"
        )
    else:
        raise ConfigError(
            f"motvla plan covers the stages (motvla.train.de_sft.DomainExpertSFT, motvla.train.ae_dp."
            f"ActionExpertDP); {configs[0]} is {kind!r}"
        )
    precision = str(trainer.get("precision", "32-true"))
    n = gpus * nodes
    budget = int(parse_bytes(gpu_memory) * 0.9)
    out = {}
    rows = []
    for s in STRATEGIES:
        g = per_gpu(m, s, n, precision, batch, seq)
        out[s] = {k: getattr(g, k) for k in ("params", "grads", "optimizer", "activations", "total")}
        ckpt_total = g.total - g.activations + g.activations_checkpointed
        if g.total <= budget:
            verdict = "fits"
            if s == "deepspeed_zero3_offload":  # what moved to the host
                cpu = (
                    (m.total * (2 if precision.startswith(("bf16", "16")) else 4) + m.trainable * 12)
                    * gpus
                    // n
                )
                verdict += f" (needs {cpu / GiB:.0f} GiB of CPU memory per node for weights and optimizer)"
        elif ckpt_total <= budget:
            verdict = "fits with activation checkpointing"
        else:
            verdict = "does not fit: " + _advice(s, g, budget, n)
        rows.append((s, g, ckpt_total, verdict))
    if as_json:
        print(json.dumps(out))
        return out
    print(
        f"[motvla plan] {configs[0]}: {m.total / 1e9:.3f}B parameters, {m.trainable / 1e6:.1f}M trainable, "
        f"{precision}, micro-batch {batch} x {seq} tokens, {nodes} node(s) x {gpus} GPU(s), "
        f"{gpu_memory} each (planning to 90%){note}"
    )
    print(
        f"  {'strategy':<26}{'params':>9}{'grads':>9}{'optim':>9}{'activ':>9}{'total':>9}{'w/ ckpt':>9}  GiB"
    )
    for s, g, ckpt_total, verdict in rows:
        cells = [g.params, g.grads, g.optimizer, g.activations, g.total, ckpt_total]
        mark = "*" if s == chosen else " "
        print(f" {mark}{s:<26}" + "".join(f"{c / GiB:>9.2f}" for c in cells) + f"  {verdict}")
    if chosen is not None:
        print(f"  * the strategy the configs name ({chosen})")
    return out


MAX_GPUS_PER_NODE = 1024
"""More GPUs per node than any machine has (8-16 today; a rack-scale NVLink domain is 72): a larger --gpus is a
typo, not a plan."""
MAX_GPUS = 1_000_000
"""More GPUs than the largest training clusters (about 10^5): a larger --gpus x --nodes is a typo."""

_LIGHTNING_NAMES = {
    "ddp": "ddp", "ddp_spawn": "ddp", "ddp_find_unused_parameters_true": "ddp", "auto": "ddp",
    "single_device": "ddp", "deepspeed_stage_2": "deepspeed_zero2", "deepspeed_stage_3": "deepspeed_zero3",
    "deepspeed_stage_3_offload": "deepspeed_zero3_offload",
}  # fmt: skip


def named_strategy(strategy: Any, configs: list[str]) -> str | None:
    """Which of :data:`STRATEGIES` ``trainer.strategy`` (as the merged configs give it) is, None when no config
    names one; a strategy the planner cannot count is refused by name, not ignored."""
    if strategy is None:
        return None
    if isinstance(strategy, str):
        if strategy in _LIGHTNING_NAMES:
            return _LIGHTNING_NAMES[strategy]
        name = strategy
    elif isinstance(strategy, dict) and isinstance(strategy.get("class_path"), str):
        name = strategy["class_path"]
        init = strategy.get("init_args") or {}
        if name.endswith("FSDP2Strategy"):
            return "fsdp2"
        if name.endswith("DDPStrategy"):
            return "ddp"
        if name.endswith("DeepSpeedStrategy"):
            return _deepspeed_kind(init)
    else:
        name = repr(strategy)
    raise ConfigError(
        f"the configs ({', '.join(configs)}) name the strategy {name}, which motvla plan cannot count; it plans "
        f"{', '.join(STRATEGIES)}: use one of configs/strategy/*.yaml"
    )


def _deepspeed_kind(init: dict[str, Any]) -> str:
    cfg = init.get("config")
    if isinstance(cfg, str):
        from motvla.train.strategies import deepspeed_config_path

        try:
            cfg = json.loads(Path(deepspeed_config_path(cfg)).read_text())
        except (OSError, json.JSONDecodeError) as e:
            raise ConfigError(f"cannot read the DeepSpeed config {cfg} of trainer.strategy ({e})") from e
    zero = (cfg or {}).get("zero_optimization") or {}
    stage = zero.get("stage", init.get("stage", 2))
    if stage == 3:
        return (
            "deepspeed_zero3_offload"
            if zero.get("offload_optimizer") or zero.get("offload_param")
            else ("deepspeed_zero3")
        )
    if stage in (1, 2):
        return "deepspeed_zero2"
    raise ConfigError(
        f"trainer.strategy's DeepSpeed ZeRO stage is {stage!r}; motvla plan counts stages 2 and 3"
    )


def _advice(strategy: str, g: PerGPU, budget: int, n: int) -> str:
    weights = g.params + g.grads + g.optimizer
    if weights > budget:
        if strategy in ("ddp", "deepspeed_zero2"):
            return "the weights alone exceed the GPU; shard them (deepspeed_zero3 or fsdp2) or use more GPUs"
        return f"the sharded weights exceed the GPU at {n} GPU(s); use more GPUs or deepspeed_zero3_offload"
    return "the activations exceed what is left; lower data.batch_size or data.max_tokens"
