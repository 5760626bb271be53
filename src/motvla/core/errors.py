"""motvla's own errors: what a user can cause and fix (a bad value or path, a checkpoint that is not the right
one, bad data, a simulator that cannot run here). The CLI prints these as one line, ``motvla <command>: error:
...``, naming the problem and the fix; anything else is a bug and keeps its traceback.

Each class also derives from the builtin error that code catching it before this hierarchy existed expects
(``ValueError`` for a bad value, ``RuntimeError`` for what cannot run). Two errors that were RuntimeErrors derive
from :class:`MotvlaError` directly and stay RuntimeErrors, so that no ``except ValueError`` starts catching them:
:class:`motvla.inference.checkpoint_files.CorruptCheckpointError` (a checkpoint that cannot be read, or is refused
as unsafe) and :class:`motvla.data.pipeline.BadDataError` (too many bad samples to go on)."""

from __future__ import annotations


class MotvlaError(Exception):
    """Base of every error a user can cause; the message names the problem and the fix."""


class ConfigError(MotvlaError, ValueError):
    """A configuration or argument that cannot work: a bad value, a missing or conflicting option."""


class CheckpointError(MotvlaError, ValueError):
    """A checkpoint or weight directory that does not match what motvla expects (layout, keys, shapes), or
    that is not safe to read."""


class DataError(MotvlaError, ValueError):
    """Data that cannot be used as it is: a shard, a sample, a dataset on disk, an observation."""


class SimulatorError(MotvlaError, RuntimeError):
    """The simulator (ManiSkill or its renderer) cannot run here or failed."""


class MissingPathError(ConfigError, FileNotFoundError):
    """A file or directory the user named (an argument, a key of a config) does not exist."""


class MissingExtraError(MotvlaError, ImportError):
    """An optional dependency is not installed; the message names the extra that brings it."""


class DivergedError(MotvlaError, FloatingPointError):
    """A non-finite loss, gradient, action or observation: the message names where, and what to change."""


__all__ = [
    "CheckpointError",
    "ConfigError",
    "DataError",
    "DivergedError",
    "MissingExtraError",
    "MissingPathError",
    "MotvlaError",
    "SimulatorError",
]
