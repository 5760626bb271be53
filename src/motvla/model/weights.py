"""Checkpoint layouts -> MoTVLA parameter names, through explicit key maps.

Every key of a source checkpoint is either mapped to a MoTVLA parameter or dropped on purpose (with
the reason in the map); anything else raises with the key names, and so does a MoTVLA parameter that
no source key fills (except the ones the caller initialises itself, e.g. the domain expert, which is
mirrored from the generalist by an explicit call).

Layouts:
- HF Qwen2/Qwen2.5 (``Qwen2ForCausalLM.save_pretrained``): ``model.layers.{i}.*`` -> ``layers.{i}.gen.*``.
- HF SigLIP (``SiglipVisionModel`` or the full ``SiglipModel``): ``[vision_model.]*`` ->
  ``vision.encoder.*``; the text tower and the pooling head are dropped.
- BAGEL (``ema.safetensors`` + ``llm_config.json`` + ``vit_config.json``): the understanding weights
  -> generalist, ``*_moe_gen`` (BAGEL's image-generation expert) and the VAE/latent modules dropped.
"""

from __future__ import annotations

import json
import re
from collections.abc import Callable
from pathlib import Path

import torch
from safetensors.torch import load_file

from motvla.core.errors import CheckpointError

# Per-layer parameter suffixes of one expert (transformers' Qwen2DecoderLayer names + QK-norm).
LAYER_SUFFIXES = (
    "self_attn.q_proj.weight",
    "self_attn.q_proj.bias",
    "self_attn.k_proj.weight",
    "self_attn.k_proj.bias",
    "self_attn.v_proj.weight",
    "self_attn.v_proj.bias",
    "self_attn.o_proj.weight",
    "mlp.gate_proj.weight",
    "mlp.up_proj.weight",
    "mlp.down_proj.weight",
    "input_layernorm.weight",
    "post_attention_layernorm.weight",
)
QK_NORM_SUFFIXES = ("q_norm.weight", "k_norm.weight")


class LazyTensor:
    """One tensor of a safetensors file, read when :meth:`load` is called (with the transforms :meth:`then` added).
    ``shape`` and ``dtype`` come from the file's header, so keys and shapes are checked before anything is read."""

    def __init__(self, file: Path, key: str, shape: tuple[int, ...], dtype: torch.dtype) -> None:
        self.file, self.key, self.dtype = file, key, dtype
        self._shape = tuple(shape)
        self._fns: list[Callable[[torch.Tensor], torch.Tensor]] = []

    @property
    def shape(self) -> tuple[int, ...]:
        t = torch.empty(self._shape, dtype=self.dtype, device="meta")
        for fn in self._fns:
            t = fn(t)
        return tuple(t.shape)

    def then(self, fn: Callable[[torch.Tensor], torch.Tensor]) -> LazyTensor:
        out = LazyTensor(self.file, self.key, self._shape, self.dtype)
        out._fns = [*self._fns, fn]
        return out

    def load(self, rows: tuple[int, int] | None = None) -> torch.Tensor:
        """The tensor, or only its rows ``start:stop`` along dimension 0 (read from the file alone: a process
        that keeps a shard of the rows reads no others). Rows are read only from a tensor without transforms."""
        from safetensors import safe_open

        if rows is not None and self._fns:
            raise ValueError(f"{self.key} is transformed on read: load it whole, then take its rows.")
        with safe_open(str(self.file), framework="pt") as f:
            t = f.get_tensor(self.key) if rows is None else f.get_slice(self.key)[rows[0] : rows[1]]
        for fn in self._fns:
            t = fn(t)
        return t

    @property
    def transformed(self) -> bool:
        return bool(self._fns)


_ST_DTYPES = {
    "F64": torch.float64,
    "F32": torch.float32,
    "F16": torch.float16,
    "BF16": torch.bfloat16,
    "I64": torch.int64,
    "I32": torch.int32,
    "I16": torch.int16,
    "I8": torch.int8,
    "U8": torch.uint8,
    "BOOL": torch.bool,
}


_ST_ITEMSIZE = {"F64": 8, "F32": 4, "F16": 2, "BF16": 2, "I64": 8, "I32": 4, "I16": 2, "I8": 1, "U8": 1, "BOOL": 1,
                "F8_E4M3": 1, "F8_E5M2": 1, "U16": 2, "U32": 4, "U64": 8}  # fmt: skip
"""Bytes per element of every safetensors dtype (also those motvla does not read: their sizes are still checked)."""

MAX_HEADER_BYTES = 100_000_000
"""The largest safetensors header read: the safetensors library's own limit (its ``MAX_HEADER_SIZE``). A header
lists names, dtypes, shapes and offsets, about 100 bytes a tensor: 100 MB is a million tensors, far past any model
(a 7B one has a few hundred), so a larger length is a corrupt or hostile file, not a big model."""


def _header(file: Path) -> dict[str, dict]:
    """A safetensors file's header (names, dtypes, shapes) without reading its tensors, checked against the file:
    the header length within :data:`MAX_HEADER_BYTES` and the file, every entry a dtype, a shape of non-negative
    ints and data offsets inside the file whose length is the shape's bytes. A truncated file, an absurd header
    length or an absurd shape is a :class:`CheckpointError` naming the file and the tensor, raised before anything
    is allocated for it."""
    import struct

    size = file.stat().st_size
    with open(file, "rb") as f:
        raw = f.read(8)
        if len(raw) != 8:
            raise CheckpointError(
                f"{file} is not a safetensors file ({size} bytes: shorter than its 8-byte header length); it is "
                "empty or truncated: write it again (export the policy again / re-save the model)."
            )
        (n,) = struct.unpack("<Q", raw)
        if n > MAX_HEADER_BYTES or n > size - 8:
            raise CheckpointError(
                f"{file} is not a readable safetensors file: its header length is {n} bytes but "
                + (
                    f"the file holds only {size - 8} after the length (truncated?)"
                    if n <= MAX_HEADER_BYTES
                    else f"the most a header can be is {MAX_HEADER_BYTES}"
                )
                + "; write it again."
            )
        try:
            header = json.loads(f.read(n))
        except (json.JSONDecodeError, UnicodeDecodeError) as e:
            raise CheckpointError(
                f"{file} is not a safetensors file: its header does not parse ({e})."
            ) from e
    if not isinstance(header, dict):
        raise CheckpointError(
            f"{file} is not a safetensors file: its header is a JSON {type(header).__name__}, not an object."
        )
    header.pop("__metadata__", None)
    data = size - 8 - n
    for key, info in header.items():
        _check_entry(file, key, info, data)
    return header


def _check_entry(file: Path, key: str, info: object, data: int) -> None:
    """One header entry: a known dtype, a shape of non-negative ints, offsets within the ``data`` bytes whose span
    is the shape's size (so a shape read from the header never asks for more memory than the file holds)."""
    where = f"{file}: tensor {key!r}"
    if not isinstance(info, dict):
        raise CheckpointError(
            f"{where} is described by a JSON {type(info).__name__}, not an object; write it again."
        )
    dtype, shape, offsets = info.get("dtype"), info.get("shape"), info.get("data_offsets")
    if dtype not in _ST_ITEMSIZE:
        raise CheckpointError(f"{where} has dtype {dtype!r}, not a safetensors dtype; write it again.")
    if not isinstance(shape, list) or not all(
        isinstance(d, int) and not isinstance(d, bool) and d >= 0 for d in shape
    ):
        raise CheckpointError(
            f"{where} has shape {shape!r}, not a list of non-negative ints; write it again."
        )
    if (
        not isinstance(offsets, list)
        or len(offsets) != 2
        or not all(isinstance(o, int) and not isinstance(o, bool) for o in offsets)
        or not 0 <= offsets[0] <= offsets[1] <= data
    ):
        raise CheckpointError(
            f"{where} has data_offsets {offsets!r}, outside the file's {data} bytes of tensor data (truncated?); "
            "write it again."
        )
    need = _ST_ITEMSIZE[dtype]
    for d in shape:
        need *= d
    if need != offsets[1] - offsets[0]:
        raise CheckpointError(
            f"{where} declares shape {shape} {dtype} ({need} bytes) but its data spans {offsets[1] - offsets[0]} "
            "bytes; the file is corrupt: write it again."
        )


def safetensors_shapes(file: Path) -> dict[str, tuple[tuple[int, ...], str]]:
    """``{name: (shape, dtype)}`` of a safetensors file from its checked header (:func:`_header`): nothing else is
    read, so what a loader is about to build can be compared with what the file holds first."""
    return {k: (tuple(v["shape"]), v["dtype"]) for k, v in _header(file).items()}


def safetensors_files(path: Path, filename: str = "model.safetensors") -> list[Path]:
    """``filename`` in ``path``, or the shards its ``.index.json`` lists (each checked to exist)."""
    single = path / filename
    index = path / f"{filename}.index.json"
    if single.is_file():
        return [single]
    if index.is_file():
        shards = sorted(set(json.loads(index.read_text())["weight_map"].values()))
        for shard in shards:
            if not (path / shard).is_file():
                raise CheckpointError(f"{index} lists the shard {shard}, which is missing from {path}.")
        return [path / s for s in shards]
    bins = sorted(p.name for p in path.glob("*.bin"))
    hint = (
        f" It holds {bins}: convert them to safetensors first (load with torch and save with "
        "safetensors.torch.save_file, or re-save with transformers' save_pretrained)."
        if bins
        else ""
    )
    raise CheckpointError(f"no {filename} or {filename}.index.json in {path}.{hint}")


def lazy_safetensors_dir(path: Path, filename: str = "model.safetensors") -> dict[str, LazyTensor]:
    """Every tensor of :func:`safetensors_files` as a :class:`LazyTensor`: nothing is read but the headers."""
    out: dict[str, LazyTensor] = {}
    for file in safetensors_files(path, filename):
        for key, info in _header(file).items():
            dtype = _ST_DTYPES.get(info.get("dtype"))
            if dtype is None:
                raise CheckpointError(
                    f"{file}: tensor {key} has dtype {info.get('dtype')!r}, not one motvla reads."
                )
            out[key] = LazyTensor(file, key, tuple(info["shape"]), dtype)
    return out


def load_safetensors_dir(path: Path, filename: str = "model.safetensors") -> dict[str, torch.Tensor]:
    """All tensors of ``filename`` in ``path``, or of the shards its ``.index.json`` lists."""
    out: dict[str, torch.Tensor] = {}
    for file in safetensors_files(path, filename):
        out.update(load_file(str(file)))
    return out


def materialize(weights: dict[str, torch.Tensor | LazyTensor]) -> dict[str, torch.Tensor]:
    """``weights`` with every :class:`LazyTensor` read."""
    return {k: v.load() if isinstance(v, LazyTensor) else v for k, v in weights.items()}


Rule = tuple[str, str | None, str]
"""(source regex, target template or None to drop, why)."""


def apply_key_map(
    source: dict[str, torch.Tensor] | dict[str, LazyTensor],
    rules: list[Rule],
    transforms: dict[str, Callable[[torch.Tensor], torch.Tensor]] | None = None,
    what: str = "checkpoint",
) -> dict[str, torch.Tensor]:
    """Renames ``source`` keys by the first matching rule; raises on keys no rule covers. :class:`LazyTensor`
    values stay lazy (their transforms run when they are read)."""
    compiled = [(re.compile(f"^{src}$"), tgt) for src, tgt, _ in rules]
    out: dict[str, torch.Tensor] = {}
    unknown = []
    for key, value in source.items():
        for rx, tgt in compiled:
            m = rx.match(key)
            if m:
                if tgt is not None:
                    new = m.expand(tgt)
                    if transforms and new in transforms:
                        fn = transforms[new]
                        value = value.then(fn) if isinstance(value, LazyTensor) else fn(value)
                    out[new] = value
                break
        else:
            unknown.append(key)
    if unknown:
        raise CheckpointError(
            f"{len(unknown)} unexpected key(s) in the {what}: {key_names(unknown)}. The checkpoint does not have "
            "the layout this loader expects (wrong model family, or a modified architecture)."
        )
    return out


def check_keys(
    loaded: dict[str, torch.Tensor],
    model_state: dict[str, torch.Tensor],
    what: str,
    allow_missing: Callable[[str], bool] = lambda k: False,
) -> None:
    """Raises if ``loaded`` misses a model key (beyond ``allow_missing``), has extra ones, or a shape differs."""
    missing = sorted(k for k in model_state if k not in loaded and not allow_missing(k))
    extra = sorted(k for k in loaded if k not in model_state)
    if missing:
        raise CheckpointError(
            f"the {what} lacks {len(missing)} key(s) the model needs: {key_names(missing)}. It is truncated, "
            "from a different configuration, or not this kind of checkpoint."
        )
    if extra:
        raise CheckpointError(
            f"the {what} has {len(extra)} key(s) the model does not: {key_names(extra)}. Check that its "
            "config matches (number of layers, QK-norm, tied embeddings)."
        )
    bad = [
        f"{k}: checkpoint {tuple(v.shape)} vs model {tuple(model_state[k].shape)}"
        for k, v in loaded.items()
        if tuple(v.shape) != tuple(model_state[k].shape)
    ]
    if bad:
        raise CheckpointError(f"shape mismatch in the {what}: {key_names(bad)}")


def key_names(keys: list[str], limit: int = 12) -> str:
    shown = ", ".join(keys[:limit])
    return shown + (f", ... (+{len(keys) - limit} more)" if len(keys) > limit else "")


def qwen2_rules(prefix: str = "") -> list[Rule]:
    """HF ``Qwen2ForCausalLM`` keys (under ``prefix``) -> the generalist."""
    p = re.escape(prefix)
    return [
        (rf"{p}model\.embed_tokens\.weight", "embed_tokens.weight", "token embeddings"),
        (
            rf"{p}model\.layers\.(\d+)\.(self_attn\.[qkvo]_proj\.(?:weight|bias))",
            r"layers.\1.gen.\2",
            "attention",
        ),
        (rf"{p}model\.layers\.(\d+)\.(mlp\.(?:gate|up|down)_proj\.weight)", r"layers.\1.gen.\2", "MLP"),
        (
            rf"{p}model\.layers\.(\d+)\.((?:input|post_attention)_layernorm\.weight)",
            r"layers.\1.gen.\2",
            "layer norms",
        ),
        (rf"{p}model\.norm\.weight", "norm.weight", "final norm"),
        (rf"{p}lm_head\.weight", "lm_head.weight", "output head"),
        (rf"{p}model\.rotary_emb\.inv_freq", None, "RoPE frequencies are recomputed from the config"),
    ]


def siglip_rules(prefix: str = "") -> list[Rule]:
    """HF SigLIP vision keys (under ``prefix``) -> the vision encoder."""
    p = re.escape(prefix)
    # Hub checkpoints nest the tower under ``vision_model.``; transformers 5 writes it flat.
    vm = rf"{p}(?:vision_model\.)?"
    return [
        (rf"{vm}head\..*", None, "SigLIP's attention-pooling head: MoTVLA uses patch tokens"),
        (rf"{vm}((?:embeddings|encoder|post_layernorm)\..*)", r"vision.encoder.\1", "vision encoder"),
        (rf"{p}text_model\..*", None, "SigLIP's text tower is not part of MoTVLA"),
        (rf"{p}logit_(?:scale|bias)", None, "SigLIP's contrastive-loss scalars"),
    ]


def bagel_rules() -> list[Rule]:
    """BAGEL's ``ema.safetensors`` keys -> generalist, vision, connector."""
    lm = r"language_model\."
    return [
        (rf"{lm}model\.layers\.\d+\..*_moe_gen\..*", None, "BAGEL's generation expert (image synthesis)"),
        (rf"{lm}model\.norm_moe_gen\.weight", None, "BAGEL's generation expert final norm"),
        (rf"{lm}model\.layers\.(\d+)\.self_attn\.([qk]_norm\.weight)", r"layers.\1.gen.\2", "QK-norm"),
        *qwen2_rules("language_model."),
        *siglip_rules("vit_model."),
        (r"connector\.(fc[12]\.(?:weight|bias))", r"vision.connector.\1", "vision connector"),
        (r"vit_pos_embed\.pos_embed", "vision.pos_embed", "2D position table after the connector"),
        (
            r"(?:time_embedder|vae2llm|llm2vae|latent_pos_embed)\..*",
            None,
            "BAGEL's VAE-latent generation path",
        ),
    ]


def bagel_transforms(patch_size: int) -> dict[str, Callable[[torch.Tensor], torch.Tensor]]:
    """BAGEL stores the patch embedding as a Linear over patches flattened (row, column, channel) (its
    ``patchify`` and ``convert_conv2d_to_linear``); SigLIP's is a Conv2d over (channel, row, column)."""
    key = "vision.encoder.embeddings.patch_embedding.weight"

    def to_conv(w: torch.Tensor) -> torch.Tensor:
        if w.ndim != 2:
            return w
        if w.shape[1] != 3 * patch_size**2:
            raise CheckpointError(
                f"BAGEL's linear patch embedding has {w.shape[1]} inputs, expected 3 * {patch_size}**2 = "
                f"{3 * patch_size**2} (vit_config.json patch_size={patch_size})."
            )
        return w.reshape(w.shape[0], patch_size, patch_size, 3).permute(0, 3, 1, 2).contiguous()

    return {key: to_conv}


def read_json(path: Path, what: str) -> dict:
    if not path.is_file():
        raise CheckpointError(f"{path} not found: {what}")
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise CheckpointError(f"{path} is not valid JSON ({e}).") from e
