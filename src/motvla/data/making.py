"""Which command makes a missing data directory: the errors for a stage input that is not there name it.

The shipped layouts (``scripts/demo.sh``, the README) tell what a path is from its parts::

    <root>/default/{shapes,maniskill}/...           motvla data default --out <root>/default
    <out>/<Env-vN>/{episodes,vqa,scenes}/<split>    motvla data maniskill --env <Env-vN> --episodes 100 --out <out>
    .../features/<Env-vN>/<split>                   motvla data cache-features --checkpoint ... --shards ... --out <path>

Anything else gets the list of ``motvla data`` commands that write shard sets.
"""

from __future__ import annotations

import os
import re
from pathlib import PurePath

_ENV_ID = re.compile(r"^[A-Za-z][A-Za-z0-9]*-v\d+$")
STAGE1_CKPT = "runs/de_sft/checkpoints/last.ckpt"
"""Where ``motvla fit --config stages/de_sft.yaml`` writes stage 1's last checkpoint."""


def cache_features_command(out: str, episodes: str | None = None, ckpt: str = STAGE1_CKPT) -> str:
    """The ``motvla data cache-features`` line that writes the feature cache ``out`` (``episodes``: its source,
    guessed from a ``features/<Env-vN>/<split>`` path when not given)."""
    if episodes is None:
        parts = PurePath(out).parts
        env, split = (parts[-2], parts[-1]) if len(parts) >= 2 else ("", "")
        episodes = (
            f"data/default/maniskill/{env}/episodes/{split}"
            if _ENV_ID.match(env) and split in ("train", "val")
            else "EPISODE_DIR"
        )
    return f"motvla data cache-features --checkpoint {ckpt} --shards {episodes} --out {out}"


def how_to_make(path: str | os.PathLike) -> str:
    """A clause naming the command that writes the shard set ``path``, e.g. "make it with `motvla data default
    --out data/default`"."""
    p = PurePath(os.fspath(path))
    parts = p.parts
    if "features" in parts:
        return (
            f"make the feature cache with `{cache_features_command(str(p))}` (after stage 1, "
            f"`motvla fit --config stages/de_sft.yaml`, has written {STAGE1_CKPT})"
        )
    for i, part in enumerate(parts[:-1]):
        if part == "default" and parts[i + 1] in ("shapes", "maniskill"):
            return f"make it with `motvla data default --out {PurePath(*parts[: i + 1])}`"
    for i, part in enumerate(parts[:-1]):
        if _ENV_ID.match(part) and parts[i + 1] in ("episodes", "vqa", "scenes"):
            out = PurePath(*parts[:i]) if i else PurePath(".")
            return (
                f"make it with `motvla data maniskill --env {part} --episodes 100 --out {out}` (--episodes: the "
                "demos attempted)"
            )
    return (
        "write it with `motvla data procedural`, `llava`, `maniskill` or `default` (see `motvla data --help`), "
        "or point the option at an existing shard set"
    )
