"""Fingerprints of weights: the frozen base's identity recorded in a stage checkpoint (from its tensors, or from
its weight files' bytes), and the trained backbone's."""

from __future__ import annotations

import hashlib
import os
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import torch

from motvla.core.errors import MissingPathError
from motvla.model import MoTVLA

SOURCES = ("generalist_dir", "bagel_dir", "init_dir")
"""Model sources read from weight directories (fingerprinted from their files)."""
MODEL_SOURCES = (*SOURCES, "generalist_ckpt")
"""Every model source besides a preset (``generalist_ckpt``: a stage-0 checkpoint, fingerprinted from its tensors)."""


def fingerprint(named_tensors: Iterable[tuple[str, torch.Tensor]]) -> str:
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

    from motvla.core.files import write_json_atomic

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
            raise MissingPathError(f"{role}={root} holds no weight or config files")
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
