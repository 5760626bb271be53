"""Stage checkpoints read without Lightning: the file, the frozen base's fingerprint, a stage-1 backbone rebuilt
from its recorded base.

A stage-1 checkpoint holds only what was trained (the expert, queries, state token, LoRA adapters, ...) and the
identity of its frozen base: the model source (preset + seed, HF / BAGEL / motvla directory), the
``model_overrides``, the variant and the fingerprint of every frozen tensor. :func:`build_stage1_backbone`
rebuilds that base the way stage 1 built it (stage 1 calls it too), :func:`load_stage1` checks it against the
fingerprint and fills in the trained tensors.
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import os
from pathlib import Path
from typing import Any

import torch

from motvla.model import MoTVLA
from motvla.model.backbone import EXPERT_SIDE, component_of
from motvla.model.config import overrides_dict
from motvla.model.lora import add_lora

SOURCES = ("generalist_dir", "bagel_dir", "init_dir")
"""Model sources read from weight directories (fingerprinted from their files)."""
MODEL_SOURCES = (*SOURCES, "generalist_ckpt")
"""Every model source besides a preset (``generalist_ckpt``: a stage-0 checkpoint, fingerprinted from its tensors)."""


class CorruptCheckpointError(RuntimeError):
    """A checkpoint file that cannot be read (truncated, corrupt, or not a checkpoint)."""


_FIX = "Resume from an earlier one (the checkpoint directory keeps the last ones) or start afresh."


def check_checkpoint_file(path: str | os.PathLike) -> Path:
    """Raises unless ``path`` is a whole torch checkpoint file: it exists, is a zip archive (what ``torch.save``
    writes) and every member passes its CRC check. Looks at the file only; nothing is unpickled."""
    import zipfile

    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"no checkpoint at {p}")
    if not zipfile.is_zipfile(p):
        raise CorruptCheckpointError(
            f"cannot read the checkpoint {p}: it is not a torch checkpoint archive (truncated, corrupt or another "
            f"kind of file). {_FIX}"
        )
    try:
        with zipfile.ZipFile(p) as z:
            bad = z.testzip()
    except (zipfile.BadZipFile, OSError, EOFError) as e:
        raise CorruptCheckpointError(
            f"cannot read the checkpoint {p} ({e}); it is corrupt or truncated. {_FIX}"
        ) from e
    if bad is not None:
        raise CorruptCheckpointError(
            f"cannot read the checkpoint {p}: its member {bad} fails its CRC check (corrupt). {_FIX}"
        )
    return p


class UnsafeCheckpointError(CorruptCheckpointError):
    """A checkpoint whose pickle names code outside the types a motvla checkpoint holds (it was not run)."""


def safe_types() -> list[Any]:
    """What a motvla checkpoint may hold besides tensors and plain containers: the project's argument types
    (a data module built in Python records its ``Source`` objects; a module given dataclass overrides records
    them) and paths. Nothing else is unpickled; a file naming any other global is refused before it runs."""
    import pathlib

    from motvla.data.pipeline import Source
    from motvla.model.action_expert import ActionExpertOverrides
    from motvla.model.config import BackboneOverrides, VisionOverrides

    return [
        Source,
        BackboneOverrides,
        VisionOverrides,
        ActionExpertOverrides,
        pathlib.Path,
        pathlib.PosixPath,
        pathlib.PurePosixPath,
    ]


def safe_load(path: str | os.PathLike, map_location: Any = "cpu", mmap: bool = False) -> Any:
    """``torch.load`` with ``weights_only=True`` and :func:`safe_types` allow-listed: tensors, containers and the
    listed types are rebuilt; any other global in the pickle (a crafted ``__reduce__``) raises
    :class:`UnsafeCheckpointError` naming it, and nothing of the file runs."""
    import pickle

    try:
        with torch.serialization.safe_globals(safe_types()):
            return torch.load(path, map_location=map_location, weights_only=True, mmap=mmap)
    except pickle.UnpicklingError as e:
        try:
            names = torch.serialization.get_unsafe_globals_in_checkpoint(path)
        except Exception:  # the names are a courtesy; the refusal stands without them
            names = []
        allowed = {f"{t.__module__}.{t.__qualname__}" for t in safe_types()}
        names = [n for n in names if n not in allowed]
        raise UnsafeCheckpointError(
            f"refused to load {path}: its pickle names {names or 'code'} besides tensors and the types a motvla "
            "checkpoint holds, so loading it could run arbitrary code. Nothing in it was run. Use checkpoints "
            "written by motvla (or re-save the weights with safetensors); do not load files from untrusted "
            f"sources. ({str(e).splitlines()[-1][:200]})"
        ) from None


# ------------------------------------------------------------------ sharded checkpoints (DeepSpeed, FSDP2)

# What DeepSpeed 0.19's ZeRO checkpoints name besides tensors and containers (their optimizer-state files)
DEEPSPEED_GLOBALS = (
    "deepspeed.utils.tensor_fragment.fragment_address",
    "deepspeed.runtime.fp16.loss_scaler.LossScaler",
    "deepspeed.runtime.zero.config.ZeroStageEnum",
)
# Keys of DeepSpeed's model-states file that are DeepSpeed's own; the rest is Lightning's checkpoint dict
_DEEPSPEED_KEYS = (
    "module", "buffer_names", "optimizer", "param_shapes", "frozen_param_shapes", "shared_params",
    "frozen_param_fragments", "lr_scheduler", "data_sampler", "random_ltd", "sparse_tensor_module_names",
    "skipped_steps", "global_steps", "global_samples", "dp_world_size", "mp_world_size",
    "checkpoint_parallel_dimensions", "ds_config", "ds_version",
)  # fmt: skip
_DCP_META = "meta.pt"  # Lightning's ModelParallelStrategy: the checkpoint dict beside the DCP shards


def sharded_format(path: str | os.PathLike) -> str | None:
    """``"deepspeed"`` (a DeepSpeed ZeRO directory), ``"dcp"`` (torch distributed checkpoint, as FSDP2 writes) or
    None (not a sharded checkpoint directory)."""
    p = Path(path)
    if not p.is_dir():
        return None
    if (p / _DCP_META).is_file() or (p / ".metadata").is_file():
        return "dcp"
    if (p / "latest").is_file() or any(p.glob("*/*model_states.pt")):
        return "deepspeed"
    return None


def _deepspeed_tag_dir(p: Path) -> Path:
    """The directory of a DeepSpeed checkpoint's tag (``latest``'s text): one path component inside ``p``. A tag
    such as ``../x`` or ``sub/x`` would make what is checked and what DeepSpeed or a converter loads differ."""
    try:
        tag = (p / "latest").read_text().strip() if (p / "latest").is_file() else "checkpoint"
    except (OSError, UnicodeDecodeError) as e:
        raise CorruptCheckpointError(
            f"cannot read the DeepSpeed checkpoint's tag {p / 'latest'} ({e}). {_FIX}"
        ) from e
    if not tag or tag in (".", "..") or any(c in tag for c in "/\\\0") or len(tag) > 255:
        raise UnsafeCheckpointError(
            f"refused to load {p}: its 'latest' file names the tag {tag[:80]!r}, which is not one directory name "
            "inside the checkpoint, so what is checked and what is loaded could differ. Nothing in it was read. A "
            "DeepSpeed checkpoint's 'latest' holds its tag's directory name (e.g. 'checkpoint')."
        )
    d = p / tag
    if d.resolve().parent != p.resolve():
        raise UnsafeCheckpointError(
            f"refused to load {p}: its tag directory {d} leads out of it (to {d.resolve()}). Nothing in it was read."
        )
    if not d.is_dir() or not any(d.glob("*model_states.pt")):
        raise CorruptCheckpointError(f"the DeepSpeed checkpoint {p} has no model states under {d}. {_FIX}")
    return d


class _DcpMetadataUnpickler:
    """Reads a DCP ``.metadata`` pickle allowing only the classes torch's checkpoint metadata is made of."""

    @staticmethod
    def check(path: Path) -> None:
        import pickle

        def allowed(module: str, name: str) -> bool:
            if module.startswith("torch.distributed.checkpoint"):
                return True
            if module == "torch" and (name == "Size" or isinstance(getattr(torch, name, None), torch.dtype)):
                return True
            return f"{module}.{name}" in (
                "torch.serialization._get_layout", "collections.OrderedDict", "pathlib.PosixPath",
                "pathlib.PurePosixPath", "builtins.set", "builtins.frozenset",
            )  # fmt: skip

        class U(pickle.Unpickler):
            def find_class(self, module: str, name: str):
                if not allowed(module, name):
                    raise UnsafeCheckpointError(
                        f"refused to load {path}: its pickle names {module}.{name}, which torch's distributed "
                        "checkpoint metadata does not hold, so loading it could run arbitrary code. Nothing in it "
                        "was run. Do not load checkpoints from untrusted sources."
                    )
                return super().find_class(module, name)

        with open(path, "rb") as f:
            try:
                U(f).load()
            except UnsafeCheckpointError:
                raise
            except Exception as e:
                raise CorruptCheckpointError(f"cannot read {path} ({type(e).__name__}: {e}). {_FIX}") from e


def check_sharded_checkpoint(path: str | os.PathLike) -> str:
    """Looks at a sharded checkpoint directory before anything unpickles it: every file is there, and every pickle
    in it names only what such a checkpoint holds (tensors, containers, :data:`DEEPSPEED_GLOBALS`, torch's DCP
    metadata). Returns its :func:`sharded_format`; raises :class:`CorruptCheckpointError` /
    :class:`UnsafeCheckpointError` naming the file."""
    return _check_sharded(Path(path))[0]


def _check_sharded(p: Path) -> tuple[str, dict[str, Any]]:
    """:func:`check_sharded_checkpoint`, also returning the checkpoint dict file it read to check the rest (FSDP2's
    ``meta.pt``, DeepSpeed's model states), so that a reader does not load it again."""
    kind = sharded_format(p)
    if kind is None:
        raise CorruptCheckpointError(
            f"{p} is a directory but not a sharded checkpoint (no DeepSpeed 'latest' / model states, no torch "
            f"distributed-checkpoint '.metadata'). {_FIX}"
        )
    if kind == "dcp":
        for f in (".metadata", _DCP_META):
            if not (p / f).is_file():
                raise CorruptCheckpointError(f"the sharded checkpoint {p} lacks its {f} (cut short?). {_FIX}")
        _DcpMetadataUnpickler.check(p / ".metadata")
        meta = safe_load(check_checkpoint_file(p / _DCP_META))  # refuses unsafe globals
        if not any(p.glob("*.distcp")):
            raise CorruptCheckpointError(f"the sharded checkpoint {p} has no .distcp shard files. {_FIX}")
        return kind, meta
    d = _deepspeed_tag_dir(p)
    files = sorted(d.glob("*.pt"))
    allowed = set(DEEPSPEED_GLOBALS) | {f"{t.__module__}.{t.__qualname__}" for t in safe_types()}
    for f in files:
        check_checkpoint_file(f)
        unsafe = [g for g in torch.serialization.get_unsafe_globals_in_checkpoint(f) if g not in allowed]
        if unsafe:
            raise UnsafeCheckpointError(
                f"refused to load {f}: its pickle names {unsafe} besides tensors and what a DeepSpeed ZeRO "
                "checkpoint holds, so loading it could run arbitrary code. Nothing in it was run. Do not load "
                "checkpoints from untrusted sources."
            )
    optim = [f for f in files if f.name.endswith("optim_states.pt")]
    states = _safe_load_with(d / _deepspeed_model_states(d), DEEPSPEED_GLOBALS)
    world = states.get("dp_world_size")
    if world is not None and optim and len(optim) != world:
        raise CorruptCheckpointError(
            f"the DeepSpeed checkpoint {p} was written by {world} processes but holds {len(optim)} optimizer-state "
            f"files (cut short?). {_FIX}"
        )
    return kind, states


def _deepspeed_model_states(d: Path) -> str:
    for name in ("mp_rank_00_model_states.pt", "zero_pp_rank_0_mp_rank_00_model_states.pt"):
        if (d / name).is_file():
            return name
    return sorted(f.name for f in d.glob("*model_states.pt"))[0]


def _safe_load_with(path: Path, extra: tuple[str, ...], map_location: Any = "cpu", mmap: bool = False) -> Any:
    import importlib

    types = []
    for g in extra:
        module, name = g.rsplit(".", 1)
        types.append(getattr(importlib.import_module(module), name))
    with torch.serialization.safe_globals(types):
        return safe_load(path, map_location=map_location, mmap=mmap)


def safe_deepspeed_load(path: str | os.PathLike, map_location: Any = None) -> Any:
    """One file of a DeepSpeed ZeRO checkpoint, read as :func:`safe_load` reads a file, with
    :data:`DEEPSPEED_GLOBALS` allowed: what :class:`motvla.strategies.DeepSpeedStrategy` has DeepSpeed's engine
    read its files with when it resumes (DeepSpeed's own reader unpickles anything)."""
    return _safe_load_with(Path(path), DEEPSPEED_GLOBALS, map_location or "cpu")


def _zero_rank(f: Path) -> int:
    import re

    m = re.search(r"zero_pp_rank_(\d+)_", f.name)
    return int(m.group(1)) if m else 0


def _consolidate_zero(d: Path, states: dict[str, Any]) -> dict[str, torch.Tensor]:
    """The trained parameters (fp32) and buffers of a ZeRO-1/2/3 checkpoint directory ``d`` (one tag), whole:
    each process's fp32 master partition (its ``*_optim_states.pt``) read with the safe loader and put back
    together by the layout rank 0's model states record (``param_shapes``). DeepSpeed's ``zero_to_fp32`` computes
    the same tensors (checked tensor for tensor on motvla's 2-process ZeRO-2 / ZeRO-3 checkpoints) but unpickles
    its files with ``weights_only=False``. Frozen parameters are not in it (the strategies exclude them)."""
    import math

    optim = sorted(d.glob("*_optim_states.pt"), key=_zero_rank)
    if not optim:
        raise CorruptCheckpointError(f"the DeepSpeed checkpoint {d} holds no *_optim_states.pt files. {_FIX}")

    def corrupt(what: str) -> CorruptCheckpointError:
        return CorruptCheckpointError(
            f"the DeepSpeed checkpoint {d} is not one ZeRO checkpoint: {what}. {_FIX}"
        )

    try:
        shapes = [dict(g) for g in states["param_shapes"]]
        buffer_names = set(states.get("buffer_names") or ())
        module = states.get("module") or {}
        shared = dict(states.get("shared_params") or {})
        flats, stage, world = [], None, None
        for f in optim:
            osd = _safe_load_with(f, DEEPSPEED_GLOBALS, mmap=True)["optimizer_state_dict"]
            stage, count = int(osd["zero_stage"]), osd["partition_count"]
            world = max(count) if isinstance(count, list) else int(count)
            key = "fp32_flat_groups" if stage == 3 else "single_partition_of_fp32_groups"
            flats.append([torch.as_tensor(g).reshape(-1) for g in osd[key]])
            paddings = osd.get("param_alignment_paddings")
    except (KeyError, TypeError, AttributeError, ValueError) as e:
        raise corrupt(f"{type(e).__name__}: {e}") from e
    if world != len(optim):
        raise corrupt(f"written by {world} processes, {len(optim)} optimizer-state files")
    for s in shapes:
        for name, shape in s.items():
            if not isinstance(name, str) or any(not isinstance(n, int) or n < 0 for n in shape):
                raise corrupt(f"the parameter {name!r} has the shape {shape!r}")
    sd: dict[str, torch.Tensor] = {
        k: (v.float() if v.is_floating_point() else v)
        for k, v in module.items()
        if k in buffer_names and isinstance(v, torch.Tensor)
    }
    if stage == 3:
        # every parameter split evenly over the processes (padded to a multiple of them): process r's flat groups,
        # joined, hold each parameter's r-th part one after the other
        joined = [torch.cat(f) for f in flats]
        avail = joined[0].numel()
        if any(j.numel() != avail for j in joined):
            raise corrupt("the processes' partitions differ in size")
        offset = 0
        for name, shape in ((k, v) for s in shapes for k, v in s.items()):
            numel = math.prod(shape)
            part = math.ceil(numel / world)
            if offset + part > avail:
                raise corrupt(f"the partitions hold {avail * world} elements, fewer than the parameters need")
            sd[name] = torch.cat([j[offset : offset + part] for j in joined])[:numel].view(shape).clone()
            offset += part
        if offset != avail:
            raise corrupt(f"the parameters use {offset * world} of the partitions' {avail * world} elements")
    else:
        # a parameter group is one flat vector split into consecutive slices, one per process; its parameters lie
        # in it one after the other (with alignment padding after each where recorded)
        if len({len(f) for f in flats}) != 1 or len(flats[0]) != len(shapes):
            raise corrupt(
                f"{len(shapes)} parameter groups but {[len(f) for f in flats]} partitions per process"
            )
        align = 2 * world  # DeepSpeed pads each group's vector to a multiple of twice the processes
        for g, group in enumerate(shapes):
            full = torch.cat([f[g] for f in flats])
            pads = paddings[g] if paddings is not None else [0] * len(group)
            if len(pads) != len(group):
                raise corrupt(f"group {g} records {len(pads)} paddings for {len(group)} parameters")
            offset = 0
            for (name, shape), pad in zip(group.items(), pads, strict=True):
                numel = math.prod(shape)
                if offset + numel > full.numel():
                    raise corrupt(f"group {g} holds {full.numel()} elements, fewer than its parameters need")
                sd[name] = full[offset : offset + numel].view(shape).clone()
                offset += numel + int(pad)
            if align * math.ceil(offset / align) != align * math.ceil(full.numel() / align):
                raise corrupt(f"group {g}'s parameters use {offset} of its {full.numel()} elements")
    for name, source in shared.items():
        if source in sd:
            sd[name] = sd[source]
    return sd


def _read_sharded(p: Path, weights: bool) -> dict[str, Any]:
    """The checkpoint dict of a sharded directory, with ``state_dict`` consolidated into whole tensors (fp32 for
    DeepSpeed, as saved for DCP) when ``weights``. Only what was saved as trainable: the strategies save the
    frozen base's tensors nowhere (stage 1 rebuilds it from its recorded source)."""
    kind, loaded = _check_sharded(p)
    if kind == "dcp":
        ckpt = loaded
        if weights:
            ckpt["state_dict"] = _dcp_state_dict(p)
        return ckpt
    d = _deepspeed_tag_dir(p)
    ckpt = {k: v for k, v in loaded.items() if k not in _DEEPSPEED_KEYS}
    if weights:
        sd = _consolidate_zero(d, loaded)
        ckpt["state_dict"] = {k.removeprefix("_forward_module."): v for k, v in sd.items()}
    return ckpt


def _dcp_state_dict(p: Path) -> dict[str, Any]:
    """The ``state_dict`` entry of a torch distributed checkpoint, whole, in this one process. Its entries are all
    tensors in motvla's checkpoints (the optimizer's are elsewhere); a pickled (byte) entry under it is refused by
    name before anything is read, and any byte entry read goes through :func:`safe_load_planner`."""
    import warnings

    import torch.distributed.checkpoint as dcp
    from torch.distributed.checkpoint.metadata import BytesStorageMetadata

    reader = dcp.FileSystemReader(p)
    metadata = reader.read_metadata()
    pickled = sorted(
        k for k, v in metadata.state_dict_metadata.items()
        if k.startswith("state_dict.") and isinstance(v, BytesStorageMetadata)
    )  # fmt: skip
    if pickled:
        raise UnsafeCheckpointError(
            f"refused to load {p}: its model state holds pickled entries ({pickled[:3]}), where a motvla "
            "checkpoint's model state holds tensors only, so loading them could run arbitrary code. Nothing in it "
            "was run. Do not load checkpoints from untrusted sources."
        )
    state: dict[str, Any] = {}
    for k, v in metadata.state_dict_metadata.items():
        if k.startswith("state_dict."):
            state[k.removeprefix("state_dict.")] = torch.empty(v.size, dtype=v.properties.dtype)
    if not state:
        return {}
    with warnings.catch_warnings():  # "assuming the intent is to load in a single process": it is
        warnings.simplefilter("ignore", UserWarning)
        with dcp_errors():
            dcp.load({"state_dict": state}, storage_reader=reader, planner=safe_load_planner(), no_dist=True)
    return state


@contextlib.contextmanager
def dcp_errors():
    """torch's distributed checkpoint wraps what its reader raises in a ``CheckpointException`` (a
    ``BaseException`` holding each rank's error and traceback): a refusal or corrupt file of ours comes out as
    itself."""
    from torch.distributed.checkpoint.api import CheckpointException

    try:
        yield
    except CheckpointException as e:
        for exc, _ in e.failures.values():
            if isinstance(exc, CorruptCheckpointError):
                raise exc from None
        raise


def safe_load_planner():
    """A load planner for ``torch.distributed.checkpoint.load``: torch's default planner, except that a pickled
    (byte) entry, which torch's planner unpickles with ``weights_only=False``, is read as :func:`safe_load` reads
    a file (tensors, containers and :func:`safe_types` only; an optimizer's ``param_groups`` are such entries).
    Anything else raises :class:`UnsafeCheckpointError` naming the entry, and nothing of it runs."""
    return _safe_planner_class()()


@functools.cache
def _safe_planner_class() -> type:
    from torch.distributed.checkpoint._traverse import set_element
    from torch.distributed.checkpoint.default_planner import DefaultLoadPlanner

    class SafeLoadPlanner(DefaultLoadPlanner):
        __doc__ = safe_load_planner.__doc__

        def load_bytes(self, read_item, value) -> None:
            import pickle

            fqn = read_item.dest_index.fqn
            try:
                with torch.serialization.safe_globals(safe_types()):
                    obj = torch.load(value, map_location="cpu", weights_only=True)
            except pickle.UnpicklingError as e:
                raise UnsafeCheckpointError(
                    f"refused to load the distributed-checkpoint entry {fqn!r}: its pickle names code besides "
                    "tensors and the types a motvla checkpoint holds, so loading it could run arbitrary code. "
                    "Nothing in it was run. Do not load checkpoints from untrusted sources. "
                    f"({str(e).splitlines()[-1][:200]})"
                ) from None
            # what torch's planner does with the object it unpickled
            if self.flatten_state_dict:
                set_element(self.original_state_dict, self.mappings[fqn], obj)
            else:
                self.state_dict[fqn] = obj

    return SafeLoadPlanner


def read_checkpoint(
    path: str | os.PathLike, map_location: str = "cpu", weights: bool = True
) -> dict[str, Any]:
    """A checkpoint's dict, or a clear error for a missing, corrupt, truncated or unsafe one.

    A file is loaded with :func:`safe_load` (``weights_only=True``): opening a crafted checkpoint runs nothing. A
    sharded directory (DeepSpeed ZeRO, FSDP2's distributed checkpoint) is checked file by file first
    (:func:`check_sharded_checkpoint`), then its ``state_dict`` is consolidated into whole tensors (skipped
    without ``weights``: the other entries only)."""
    if Path(path).is_dir():
        ckpt = _read_sharded(Path(path), weights)
        if map_location == "cpu" or "state_dict" not in ckpt:
            return ckpt
        return {**ckpt, "state_dict": {k: v.to(map_location) for k, v in ckpt["state_dict"].items()}}
    p = check_checkpoint_file(path)
    try:
        ckpt = safe_load(p, map_location=map_location)
    except UnsafeCheckpointError:
        raise
    except Exception as e:
        raise CorruptCheckpointError(
            f"cannot read the checkpoint {p} ({type(e).__name__}: {e}); it is corrupt or truncated. {_FIX}"
        ) from e
    if not isinstance(ckpt, dict):
        raise CorruptCheckpointError(
            f"{p} holds a {type(ckpt).__name__}, not a checkpoint dict; it is not a motvla checkpoint."
        )
    return ckpt


def fingerprint(named_tensors: list[tuple[str, torch.Tensor]]) -> str:
    """sha256 over the names, shapes, dtypes and bytes of tensors (the frozen base's identity)."""
    h = hashlib.sha256()
    for name, t in named_tensors:
        t = t.detach()
        h.update(f"{name}:{tuple(t.shape)}:{t.dtype};".encode())
        h.update(t.contiguous().cpu().view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    return h.hexdigest()


# What a model directory's weights are in (hashed whole); its config and tokenizer files are hashed too
_WEIGHT_FILES = ("*.safetensors", "*.bin", "*.pt", "*.json", "*.txt", "*.model")
FILES_PREFIX = "files:"


def _file_sha256(path: Path) -> str:
    """sha256 of a file's bytes, remembered per (path, size, mtime) in ``~/.cache/motvla/file-sha256.json``
    (``MOTVLA_CACHE_DIR``): a 28 GB base is read once per machine, not at every start."""
    import json

    from motvla.locks import write_json_atomic

    cache_file = (
        Path(os.environ.get("MOTVLA_CACHE_DIR", Path.home() / ".cache" / "motvla")) / "file-sha256.json"
    )
    st = path.stat()
    key = f"{path.resolve()}:{st.st_size}:{st.st_mtime_ns}"
    try:
        cache = json.loads(cache_file.read_text())
    except (OSError, ValueError):
        cache = {}
    if key in cache:
        return cache[key]
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 24), b""):
            h.update(block)
    cache[key] = h.hexdigest()
    try:
        cache_file.parent.mkdir(parents=True, exist_ok=True)
        write_json_atomic(cache_file, cache)
    except OSError:  # a read-only home: the hash is still right, only not remembered
        pass
    return cache[key]


def files_fingerprint(dirs: dict[str, str | os.PathLike]) -> str:
    """The identity of model directories from their files: for each role (``generalist_dir``, ``vision_dir``,
    ...) every weight, config and tokenizer file's relative name, size and sha256. Reads the files, never the
    model's tensors (which under ZeRO-3 / FSDP2 no process holds whole)."""
    h = hashlib.sha256()
    for role in sorted(dirs):
        root = Path(dirs[role])
        files = sorted({f for pat in _WEIGHT_FILES for f in root.rglob(pat) if f.is_file()})
        files = [f for f in files if not f.name.startswith(".")]
        if not files:
            raise FileNotFoundError(f"{role}={root} holds no weight or config files")
        for f in files:
            h.update(f"{role}/{f.relative_to(root)}:{f.stat().st_size}:{_file_sha256(f)};".encode())
    return h.hexdigest()


def base_fingerprint(
    hp: dict[str, Any], frozen: list[tuple[str, torch.Tensor]], kind: str | None = None
) -> str:
    """The frozen base's identity as a stage-1 checkpoint records it.

    A base read from model directories (``generalist_dir`` / ``vision_dir`` / ``bagel_dir`` / ``init_dir``) is
    ``"files:"`` + the sha256 of :func:`files_fingerprint`, the frozen tensors' names and shapes (not their
    bytes) and the build options (``model_overrides``, ``init_seed``: what the frozen parts the files do not
    hold are initialised from). A preset, and checkpoints written before this (``kind="tensors"``: a recorded
    hash without the prefix), fingerprint the frozen tensors' bytes (:func:`fingerprint`)."""
    dirs = {k: hp[k] for k in (*SOURCES, "vision_dir") if hp.get(k)}
    if not dirs or kind == "tensors":
        return fingerprint(frozen)
    import json

    h = hashlib.sha256(files_fingerprint(dirs).encode())
    for name, t in frozen:  # the whole shape (a ZeRO-3 partition's tensor is empty, its ds_shape whole)
        h.update(f"{name}:{tuple(getattr(t, 'ds_shape', t.shape))}:{t.dtype};".encode())
    build = {"model_overrides": hp.get("model_overrides"), "init_seed": hp.get("init_seed", 0)}
    h.update(json.dumps(build, sort_keys=True, default=str).encode())
    return FILES_PREFIX + h.hexdigest()


def recorded_kind(base_hash: str | None) -> str | None:
    """``"files"`` or ``"tensors"``: how a recorded base hash was taken (None: none recorded)."""
    if base_hash is None:
        return None
    return "files" if str(base_hash).startswith(FILES_PREFIX) else "tensors"


def trained_fingerprint(model: MoTVLA) -> str:
    """A loaded stage-1 backbone's identity as stage 2 and the feature cache record it (``trained_hash``): its
    whole state (frozen base and trained tensors) under the stage module's ``model.`` names."""
    return fingerprint(sorted((f"model.{k}", v) for k, v in model.state_dict().items()))


def stage1_source(hp: dict[str, Any]) -> str:
    """A stage-1 run's model source in words (``bagel_dir=/models/BAGEL``, ``preset=debug,init_seed=0``)."""
    for k in MODEL_SOURCES:
        if hp.get(k):
            return f"{k}={hp[k]}"
    return f"preset={hp.get('preset')},init_seed={hp.get('init_seed', 0)}"


def build_stage1_backbone(hp: dict[str, Any], sharding: Any = None) -> MoTVLA:
    """The backbone a stage-1 run starts from: its model source with ``model_overrides``, built under
    ``init_seed`` (random parts are a function of it), re-initialised for the ``scratch`` variant, with LoRA
    adapters injected when ``lora_rank > 0``. ``hp`` holds :class:`motvla.stages.de_sft.DomainExpertSFT`'s
    arguments.

    With ``sharding`` (a strategy's ``sharded_build()``: :class:`motvla.strategies.FSDP2Build` or
    :class:`motvla.strategies.Zero3Build`) a model read from weight directories is built into each process's part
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
            raise ValueError(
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
        raise ValueError(
            f"this checkpoint was not written by the {stage} stage (no 'motvla' section with stage {stage!r}); "
            f"pass a checkpoint from `motvla fit --config {STAGE_CONFIGS[stage]}`."
        )
    if meta["base_hash"] != base_hash:
        raise ValueError(
            f"the checkpoint was trained on another frozen base ({meta['base_source']}, hash "
            f"{str(meta['base_hash'])[:12]}) than this run builds ({source}, hash {str(base_hash)[:12]}); "
            "use the same model source and init_seed as the run that wrote it."
        )
    # Checkpoints from before prompt formats existed were all ChatML.
    fmt = meta.get("config", {}).get("prompt_format", "chatml")
    if fmt != model.config.prompt_format:
        raise ValueError(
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
        raise ValueError(
            f"the checkpoint's trained parameters differ from this run's: missing {missing[:5]}, unexpected "
            f"{extra[:5]}. Was it trained with another `trainable` / `lora_rank` setting?"
        )


def load_stage1(path: str | os.PathLike, stage: str = "de_sft") -> tuple[MoTVLA, dict[str, Any]]:
    """The backbone of a stage-1 checkpoint (or, with ``stage="generalist_pretrain"``, of stage 0's): the frozen
    base rebuilt from its recorded source, checked against the recorded fingerprint, with the trained tensors
    loaded. Returns (model in eval mode, the checkpoint's ``motvla`` section + ``path``, ``global_step`` and
    ``trained_hash``, the fingerprint of the loaded backbone)."""
    p = Path(path)
    config = STAGE_CONFIGS[stage]
    if not p.exists():
        name = STAGE_NAMES[stage]
        raise FileNotFoundError(
            f"no {name} checkpoint at {p}; train {name} first (`motvla fit --config {config}`, which writes "
            f"runs/{stage}/checkpoints/last.ckpt) or point the option at an existing one."
        )
    ckpt = read_checkpoint(p)
    meta = ckpt.get("motvla")
    if "hyper_parameters" not in ckpt or (meta or {}).get("stage") != stage:
        found = (meta or {}).get("stage")
        raise ValueError(
            f"{p} is not a {stage} checkpoint (its 'motvla' section names stage {found!r}); pass the checkpoint "
            f"of `motvla fit --config {config}`."
        )
    hp = ckpt["hyper_parameters"]
    model = build_stage1_backbone(hp)
    trained = set(meta["trainable"])
    base_hash = None
    if hp.get("variant", "expert") != "generalist":
        frozen = [(n, q) for n, q in model.named_parameters() if n not in trained]
        base_hash = base_fingerprint(hp, frozen, recorded_kind(meta.get("base_hash")))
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
    ref = {
        "path": str(p.resolve()),
        "global_step": ckpt.get("global_step"),
        "trained_hash": trained_fingerprint(model),
    }
    return model, {**meta, **ref}


def backbone_ref(meta: dict[str, Any]) -> dict[str, Any]:
    """What a stage-2 checkpoint or feature cache records about the stage-1 backbone it used (or, for the
    generalist-only baseline, the stage-0 checkpoint: ``stage`` names which)."""
    return {
        **{k: meta[k] for k in ("path", "base_hash", "trained_hash", "global_step")},
        "stage": meta["stage"],
    }
