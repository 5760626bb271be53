"""Checkpoint files and sharded checkpoint directories, read safely: a ``.ckpt`` file, DeepSpeed's ZeRO directory
(consolidated from tensors read with the safe loader, never through ``zero_to_fp32``) and torch's distributed
checkpoint (DCP, FSDP2), each checked before it is read and unpickled only within the allow-list
(:func:`safe_types`). :func:`read_checkpoint` is the one entry point for any layout."""

from __future__ import annotations

import contextlib
import functools
import os
from pathlib import Path
from typing import Any

import torch

from motvla.core.errors import MissingPathError, MotvlaError


class CorruptCheckpointError(MotvlaError, RuntimeError):
    """A checkpoint file that cannot be read (truncated, corrupt, or not a checkpoint)."""


_FIX = "Resume from an earlier one (the checkpoint directory keeps the last ones) or start afresh."


def check_checkpoint_file(path: str | os.PathLike) -> Path:
    """Raises unless ``path`` is a whole torch checkpoint file: it exists, is a zip archive (what ``torch.save``
    writes) and every member passes its CRC check. Looks at the file only; nothing is unpickled."""
    import zipfile

    p = Path(path)
    if not p.is_file():
        raise MissingPathError(f"no checkpoint at {p}")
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
    :data:`DEEPSPEED_GLOBALS` allowed: what :class:`motvla.train.strategies.DeepSpeedStrategy` has DeepSpeed's engine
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
