"""Configuration of the MoTVLA reasoning backbone and its named size presets.

The generalist follows the Qwen2/Qwen2.5 architecture (optionally with BAGEL's QK-norm); the domain
expert mirrors every decoder weight of it. All presets live in :data:`PRESETS`.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any, Literal

from transformers import Qwen2Config, SiglipVisionConfig

from motvla.core.errors import ConfigError
from motvla.core.names import Preset  # noqa: F401 - the names of PRESETS (a test keeps the two equal)

AttnBackend = Literal["auto", "sdpa", "flex"]
PromptFormat = Literal["chatml", "chat_template", "bagel"]
PROMPT_FORMATS = ("chatml", "chat_template", "bagel")


def compiles_attention(config: Any, device_type: str) -> bool:
    """Whether a model of ``config`` runs compiled flex attention on ``device_type`` (``cuda``, ``cpu``): flex is
    the backend there (``attn_backend`` flex, or auto on CUDA) and the kernel is compiled (always on CUDA; off it
    with ``compile_attention``)."""
    backend = config.attn_backend
    flex = backend == "flex" or (backend == "auto" and device_type == "cuda")
    return flex and (device_type == "cuda" or bool(getattr(config, "compile_attention", False)))


@dataclass
class VisionConfig:
    """SigLIP vision tower (transformers ``SiglipVisionModel``) and the connector into the LLM width."""

    image_size: int = 384
    """Input resolution in pixels (square). Images of another size are rejected, not resized silently."""
    patch_size: int = 14
    hidden_size: int = 1152
    intermediate_size: int = 4304
    num_hidden_layers: int = 27
    num_attention_heads: int = 16
    layer_norm_eps: float = 1e-6
    hidden_act: str = "gelu_pytorch_tanh"
    connector_act: str = "gelu_pytorch_tanh"
    """Activation of the two-layer connector MLP (vision width -> LLM width -> LLM width)."""
    pos_embed_grid: int = 0
    """BAGEL's NaViT position layout when > 0 (BAGEL's ``vit_max_num_patch_per_side``, 70): patch (row r,
    column c) of an image takes the position id ``r * pos_embed_grid + c`` both in SigLIP's learned position
    table (``pos_embed_grid**2`` rows) and in a fixed 2-D sin-cos table added after the connector (BAGEL's
    ``vit_pos_embed``). The image side must then be a multiple of ``patch_size``, at most
    ``pos_embed_grid * patch_size``. 0: transformers' SigLIP (positions 0..P-1 of its own
    ``(image_size // patch_size)**2`` table, nothing added after the connector)."""

    def __post_init__(self) -> None:
        if self.pos_embed_grid > 0:
            if self.image_size % self.patch_size:
                raise ConfigError(
                    f"vision.image_size={self.image_size} is not a multiple of patch_size={self.patch_size}, "
                    "which BAGEL's NaViT patching needs (pos_embed_grid > 0); use "
                    f"{self.image_size // self.patch_size * self.patch_size} (BAGEL resizes to a multiple of the "
                    "patch size too)."
                )
            side = self.image_size // self.patch_size
            if side > self.pos_embed_grid:
                raise ConfigError(
                    f"vision.image_size={self.image_size} gives a {side}x{side} patch grid, larger than the "
                    f"position table's {self.pos_embed_grid}x{self.pos_embed_grid}; use image_size <= "
                    f"{self.pos_embed_grid * self.patch_size}."
                )

    @property
    def num_image_tokens(self) -> int:
        return (self.image_size // self.patch_size) ** 2

    def to_hf(self) -> SiglipVisionConfig:
        # In BAGEL's layout SigLIP's position table covers the largest grid, not the input resolution.
        table_size = self.pos_embed_grid * self.patch_size if self.pos_embed_grid > 0 else self.image_size
        return SiglipVisionConfig(
            hidden_size=self.hidden_size,
            intermediate_size=self.intermediate_size,
            num_hidden_layers=self.num_hidden_layers,
            num_attention_heads=self.num_attention_heads,
            num_channels=3,
            image_size=table_size,
            patch_size=self.patch_size,
            hidden_act=self.hidden_act,
            layer_norm_eps=self.layer_norm_eps,
            vision_use_head=False,
        )


@dataclass
class MoTVLAConfig:
    """Reasoning backbone: Qwen2-style generalist + mirrored domain expert + learnable queries + vision."""

    vocab_size: int = 151936
    hidden_size: int = 896
    intermediate_size: int = 4864
    num_hidden_layers: int = 24
    num_attention_heads: int = 14
    num_key_value_heads: int = 2
    head_dim: int | None = None
    """Per-head width; ``None`` means ``hidden_size // num_attention_heads`` (Qwen2's rule)."""
    max_position_embeddings: int = 32768
    """Longest token sequence (prompt + image tokens + queries or generated tokens) accepted."""
    rope_theta: float = 1000000.0
    rms_norm_eps: float = 1e-6
    hidden_act: str = "silu"
    tie_word_embeddings: bool = True
    generalist_qk_norm: bool = False
    """Per-head RMSNorm on queries/keys before RoPE in the generalist (BAGEL's Qwen2 has it, HF Qwen2.5 not)."""
    expert_qk_norm: bool | None = None
    """QK-norm in the domain expert; ``None`` mirrors the generalist. The paper's expert has it."""
    num_queries: int = 16
    """Learnable query tokens decoded by the domain expert in one pass (the fast-reasoning length)."""
    state_dim: int = 0
    """Width of the robot state read by the fast-reasoning state token (:mod:`motvla.model.state`); 0 = no
    state token (the paper's model: the expert decodes the queries alone)."""
    vision: VisionConfig | None = field(default_factory=VisionConfig)
    prompt_format: PromptFormat = "chatml"
    """How prompts become tokens, and where images sit in them; it belongs to the base the generalist was
    trained with (:mod:`motvla.model.prompting`):

    - ``chatml``: Qwen2.5's ChatML written out (a ``You are a helpful assistant.`` system turn, role names);
      an image is ``<|vision_start|>`` (text) + its tokens (one full segment, one RoPE position each) +
      ``<|vision_end|>`` (text). Random-init presets use it.
    - ``chat_template``: the tokenizer's own chat template (an HF Qwen2.5 directory's), images laid out as in
      ``chatml``.
    - ``bagel``: BAGEL's format: every text element ``<|im_start|>{text}<|im_end|>`` with no system turn and
      no role names, the answer after ``<|im_start|>``; an image is one full split of ``<|vision_start|>`` +
      its tokens + ``<|vision_end|>`` at a single RoPE position (the next element continues one position
      later)."""
    attn_backend: AttnBackend = "auto"
    """``sdpa``: dense bool mask (CPU and GPU); ``flex``: flex-attention block mask (forward-only on CPU);
    ``auto``: flex on CUDA, sdpa elsewhere."""
    compile_attention: bool = False
    """Compile flex attention (``torch.compile``, one graph per sequence length: see the data modules'
    ``length_buckets``) off CUDA too, forward only there; on CUDA flex is always compiled (the fused kernel)."""

    def __post_init__(self) -> None:
        if isinstance(self.vision, dict):
            self.vision = VisionConfig(**self.vision)
        if self.head_dim is None:
            if self.hidden_size % self.num_attention_heads:
                raise ConfigError(
                    f"hidden_size={self.hidden_size} is not divisible by num_attention_heads="
                    f"{self.num_attention_heads}; set head_dim explicitly."
                )
            self.head_dim = self.hidden_size // self.num_attention_heads
        if self.num_attention_heads % self.num_key_value_heads:
            raise ConfigError(
                f"num_attention_heads={self.num_attention_heads} must be a multiple of "
                f"num_key_value_heads={self.num_key_value_heads} (grouped-query attention)."
            )
        if self.num_queries < 1:
            raise ConfigError(f"num_queries must be >= 1, got {self.num_queries}.")
        if self.state_dim < 0:
            raise ConfigError(f"state_dim must be >= 0 (0 = no state token), got {self.state_dim}.")
        if self.prompt_format not in PROMPT_FORMATS:
            raise ConfigError(f"prompt_format must be one of {PROMPT_FORMATS}, got {self.prompt_format!r}.")
        if self.attn_backend not in ("auto", "sdpa", "flex"):
            raise ConfigError(f"attn_backend must be 'auto', 'sdpa' or 'flex', got {self.attn_backend!r}.")

    @property
    def num_expert_tokens(self) -> int:
        """Tokens the domain expert decodes: the state token (if any) and the queries."""
        return self.num_queries + (1 if self.state_dim > 0 else 0)

    @property
    def expert_has_qk_norm(self) -> bool:
        return self.generalist_qk_norm if self.expert_qk_norm is None else self.expert_qk_norm

    def to_qwen2(self) -> Qwen2Config:
        """The transformers ``Qwen2Config`` the decoder components are built from."""
        cfg = Qwen2Config(
            vocab_size=self.vocab_size,
            hidden_size=self.hidden_size,
            intermediate_size=self.intermediate_size,
            num_hidden_layers=self.num_hidden_layers,
            num_attention_heads=self.num_attention_heads,
            num_key_value_heads=self.num_key_value_heads,
            head_dim=self.head_dim,
            max_position_embeddings=self.max_position_embeddings,
            rope_theta=self.rope_theta,
            rms_norm_eps=self.rms_norm_eps,
            hidden_act=self.hidden_act,
            tie_word_embeddings=self.tie_word_embeddings,
            use_sliding_window=False,
        )
        cfg._attn_implementation = "sdpa"
        return cfg

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> MoTVLAConfig:
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise ConfigError(f"unknown MoTVLAConfig fields {unknown}; known fields: {sorted(names)}")
        return cls(**d)

    def replace(self, **overrides: Any) -> MoTVLAConfig:
        """A copy with ``overrides`` applied; ``vision`` may be given as a dict of VisionConfig fields."""
        names = {f.name for f in dataclasses.fields(self)}
        unknown = sorted(set(overrides) - names)
        if unknown:
            raise ConfigError(f"unknown MoTVLAConfig overrides {unknown}; known fields: {sorted(names)}")
        vision = overrides.pop("vision", self.vision)
        if isinstance(vision, dict):
            base = self.vision if self.vision is not None else VisionConfig()
            vision = dataclasses.replace(base, **vision)
        return dataclasses.replace(self, vision=vision, **overrides)


def _debug() -> MoTVLAConfig:
    # Tiny, but with every feature a real preset has: GQA, QK-norm (BAGEL-style, mirrored into the
    # expert), vision, tied head.
    return MoTVLAConfig(
        hidden_size=64,
        intermediate_size=128,
        num_hidden_layers=2,
        num_attention_heads=4,
        num_key_value_heads=2,
        max_position_embeddings=512,
        generalist_qk_norm=True,
        num_queries=16,
        vision=VisionConfig(
            image_size=32,
            patch_size=8,
            hidden_size=32,
            intermediate_size=64,
            num_hidden_layers=2,
            num_attention_heads=2,
        ),
    )


def _small() -> MoTVLAConfig:
    # The CPU default workload of the latency benchmark: a ~100M-parameter generalist (with the
    # Qwen2 vocabulary tied) and 256 image tokens.
    return MoTVLAConfig(
        hidden_size=512,
        intermediate_size=1536,
        num_hidden_layers=8,
        num_attention_heads=8,
        num_key_value_heads=2,
        max_position_embeddings=4096,
        num_queries=16,
        vision=VisionConfig(
            image_size=128,
            patch_size=8,
            hidden_size=256,
            intermediate_size=1024,
            num_hidden_layers=4,
            num_attention_heads=4,
        ),
    )


def _qwen25_05b() -> MoTVLAConfig:
    # Qwen2.5-0.5B dimensions (the paper's MoTVLA-1B) with SigLIP2-so400m/14 at 384 px. QK-norm as in
    # BAGEL's generalist, which the paper starts from; the expert mirrors it.
    return MoTVLAConfig(
        hidden_size=896,
        intermediate_size=4864,
        num_hidden_layers=24,
        num_attention_heads=14,
        num_key_value_heads=2,
        tie_word_embeddings=True,
        generalist_qk_norm=True,
        vision=VisionConfig(),
    )


def _qwen25_7b() -> MoTVLAConfig:
    # The paper's MoTVLA-14B: BAGEL-7B-MoT's understanding model (Qwen2.5-7B dimensions + QK-norm, untied head)
    # and a mirrored expert, with the vision tower and prompt format MoTVLA.from_bagel builds for it (SigLIP
    # so400m/14 minus its last layer, BAGEL's 70x70 position grid, 378 px).
    return MoTVLAConfig(
        vocab_size=152064,
        hidden_size=3584,
        intermediate_size=18944,
        num_hidden_layers=28,
        num_attention_heads=28,
        num_key_value_heads=4,
        tie_word_embeddings=False,
        generalist_qk_norm=True,
        vision=VisionConfig(image_size=378, num_hidden_layers=26, pos_embed_grid=70),
        prompt_format="bagel",
    )


PRESETS = {
    "debug": _debug,
    "small": _small,
    "0.5b": _qwen25_05b,
    "7b": _qwen25_7b,
}
"""Named size presets. ``debug`` is what tests and CI use; ``small`` is the CPU benchmark workload."""


def preset(name: str, **overrides: Any) -> MoTVLAConfig:
    """The config of preset ``name`` with ``overrides`` applied."""
    if name not in PRESETS:
        raise ConfigError(f"unknown preset {name!r}; choose one of {sorted(PRESETS)}")
    return PRESETS[name]().replace(**overrides)


# ---------------------------------------------------------------------- typed overrides (the stages' YAML schema)


def _attribute_docs(cls: type) -> dict[str, str]:
    """The attribute docstrings of a dataclass (the string literal under each field), from its source."""
    import ast
    import inspect
    import itertools
    import textwrap

    tree = ast.parse(textwrap.dedent(inspect.getsource(cls)))
    body = tree.body[0].body
    docs = {}
    for a, b in itertools.pairwise(body):
        if (
            isinstance(a, ast.AnnAssign)
            and isinstance(a.target, ast.Name)
            and isinstance(b, ast.Expr)
            and isinstance(b.value, ast.Constant)
            and isinstance(b.value.value, str)
        ):
            docs[a.target.id] = " ".join(b.value.value.split())
    return docs


def overrides_class(base: type, name: str, nested: dict[str, type] | None = None) -> type:
    """A dataclass with every field of ``base`` optional (``None`` = keep the base model's value): the typed
    form of "change these fields", so that the parser names a misspelt field and ``--help`` documents each."""
    import typing

    nested = nested or {}
    hints = typing.get_type_hints(base)
    docs = _attribute_docs(base)
    specs = []
    for f in dataclasses.fields(base):
        typ = nested.get(f.name, hints[f.name])
        specs.append((f.name, typing.Optional[typ], dataclasses.field(default=None)))  # noqa: UP045
    cls = dataclasses.make_dataclass(name, specs)
    lines = [
        f"Fields of :class:`{base.__name__}` to change; None keeps the base model's value.",
        "",
        "Attributes:",
    ]
    lines += [f"    {f.name}: {docs.get(f.name, f.name)}" for f in dataclasses.fields(base)]
    cls.__doc__ = "\n".join(lines)
    cls.__module__ = base.__module__  # where the class is assigned to its name, for the parser
    return cls


VisionOverrides = overrides_class(VisionConfig, "VisionOverrides")
BackboneOverrides = overrides_class(MoTVLAConfig, "BackboneOverrides", {"vision": VisionOverrides})


def overrides_dict(o: Any, base: type = MoTVLAConfig, what: str = "model_overrides") -> dict[str, Any]:
    """Overrides as keyword arguments for ``base``: from an :func:`overrides_class` instance (what the CLI parses;
    unset fields dropped, nested dataclasses as dicts of their set fields) or a plain dict (checked by name)."""
    if o is None:
        return {}
    names = set(base.__dataclass_fields__)
    if isinstance(o, dict):
        unknown = sorted(set(o) - names)
        if unknown:
            raise ConfigError(
                f"unknown {what} field(s) {unknown}; the fields of {base.__name__} are {sorted(names)}"
            )
        return dict(o)
    out = {}
    for f in dataclasses.fields(o):
        v = getattr(o, f.name)
        if v is None:
            continue
        out[f.name] = (
            {k: x for k, x in dataclasses.asdict(v).items() if x is not None}
            if dataclasses.is_dataclass(v)
            else v
        )
    return out
