"""One writer per output directory, and temporary names that two writers cannot share.

Every motvla command that writes a directory (``motvla data ...``, the feature cache, ``motvla data stats``,
``save_pretrained``, ``motvla evaluate --out``, a training run's checkpoint directory) holds an
:class:`OutputLock` on it while it writes: ``<dir>/.motvla.lock``, created atomically (``O_CREAT | O_EXCL``)
and holding who owns it (pid, host, command, start time). A second writer is refused with
:class:`OutputLockedError`, which names the owner, instead of both reporting success while one silently
replaced the other's files.

A lock whose owner has died on this host (its pid is gone, or now belongs to another process) is stale: the
next writer removes it with a warning and takes it. A lock written on another host is never judged stale
automatically (this host cannot see that process); the error says how to remove it by hand.

Files are written under :func:`temp_path` names (``.<name>.tmp-<pid>-<random hex>``) and renamed into
place; :func:`remove_temp_files` deletes the ones a killed writer left behind (and the older fixed
``<name>.tmp`` names) when the next writer starts.
"""

from __future__ import annotations

import contextlib
import datetime
import json
import logging
import os
import re
import secrets
import shutil
import socket
import sys
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar

from motvla.core.errors import ConfigError, MissingPathError, MotvlaError

log = logging.getLogger("motvla.core.files")

LOCK_NAME = ".motvla.lock"
"""The lock file inside a locked directory."""

TEMP_RE = re.compile(r"^.+\.tmp(?:-(?P<pid>\d+)(?:-[0-9a-f]+)?)?$")
"""motvla's temporary names: ``.<name>.tmp-<pid>-<hex>`` (now), ``.<name>.tmp-<pid>`` and ``<name>.tmp``
(older writers)."""

_HELD: dict[tuple[int, int], _Held] = {}
_HELD_GUARD = threading.Lock()


class OutputLockedError(MotvlaError, RuntimeError):
    """Another writer holds the output directory (or its lock file cannot be read)."""


class _Held:
    """This process's hold on one directory: which thread, how deeply nested, and the lock file's token."""

    def __init__(self, token: str) -> None:
        self.pid = os.getpid()
        self.thread = threading.get_ident()
        self.depth = 1
        self.token = token


def temp_path(path: str | os.PathLike) -> Path:
    """A temporary name beside ``path`` that no other writer uses: ``.<name>.tmp-<pid>-<8 hex>``.

    The pid lets :func:`remove_temp_files` leave a live writer's file alone; the random part keeps two writers
    with the same pid (two hosts, or a container restart) apart.
    """
    path = Path(path)
    return path.with_name(f".{path.name}.tmp-{os.getpid()}-{secrets.token_hex(4)}")


def write_json_atomic(path: str | os.PathLike, obj: Any, **dump: Any) -> None:
    """Writes ``obj`` as JSON to ``path`` through a :func:`temp_path` and a rename: a reader sees the old file or
    the new one, never half of one (``dump``: :func:`json.dumps` options)."""
    tmp = temp_path(path)
    tmp.write_text(json.dumps(obj, **dump))
    os.replace(tmp, path)


def pid_alive(pid: int) -> bool:
    """Whether a process with this pid exists on this host (one of another user counts as alive)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    except OverflowError:
        return False
    return True


def remove_temp_files(directory: str | os.PathLike, what: str = "motvla") -> list[Path]:
    """Deletes the temporary files (:data:`TEMP_RE`) that killed writers left directly in ``directory``.

    A file whose pid is alive on this host and is not this process belongs to a writer that is still running
    and is kept. This process's own pid is not: this is called before this process writes any, so such a file
    is from an earlier process that had the same pid. Logs what was removed and returns it.
    """
    removed = []
    try:
        entries = list(os.scandir(directory))
    except FileNotFoundError:
        return removed
    for e in entries:
        m = TEMP_RE.match(e.name)
        if m is None or not e.is_file(follow_symlinks=False):
            continue
        pid = m.group("pid")
        if pid is not None and int(pid) != os.getpid() and pid_alive(int(pid)):
            continue
        try:
            os.unlink(e.path)
        except FileNotFoundError:
            continue
        removed.append(Path(e.path))
    if removed:
        names = ", ".join(p.name for p in removed[:10]) + (" ..." if len(removed) > 10 else "")
        log.warning(
            "[%s] removed %d temporary file(s) left in %s by an earlier run that was killed: %s",
            what,
            len(removed),
            directory,
            names,
        )
    return removed


def _boot_id() -> str | None:
    try:
        return Path("/proc/sys/kernel/random/boot_id").read_text().strip()
    except OSError:
        return None


def _pid_start(pid: int) -> str | None:
    """The process's start time in clock ticks since boot (Linux), which tells a reused pid apart."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    return stat.rsplit(")", 1)[1].split()[19]


def _describe(owner: dict[str, Any]) -> str:
    return (
        f"pid {owner.get('pid')} on host {owner.get('host')!r}, {owner.get('what')!r}, "
        f"command `{owner.get('command')}`, started {owner.get('started')}"
    )


class OutputLock:
    """Makes ``directory`` exclusive to one writer while held (a context manager, or acquire() / release()).

    Args:
        directory: the output directory; created if missing (unless ``create=False``).
        what: what writes it, e.g. ``"motvla data procedural"``; recorded in the lock and named in errors.
        create: whether to create a missing directory (otherwise FileNotFoundError).
        clean: whether to remove the temporary files of killed writers (:func:`remove_temp_files`) on
            acquiring it.

    Nesting: the thread that holds a directory may lock it again (e.g. ``cache_features`` around
    ``write_shards`` into the same directory); the inner lock is a no-op and the file is removed when the
    outermost one is released. Another thread of the same process, or a forked child, is refused like any
    other writer.
    """

    def __init__(
        self, directory: str | os.PathLike, what: str, *, create: bool = True, clean: bool = True
    ) -> None:
        self.directory = Path(directory)
        self.what = what
        self.create = create
        self.clean = clean
        self.path = self.directory / LOCK_NAME
        self._held = False
        self._key_held: tuple[int, int] = (-1, -1)

    def __enter__(self) -> OutputLock:
        self.acquire()
        return self

    def __exit__(self, *exc: object) -> None:
        self.release()

    @property
    def _key(self) -> tuple[int, int]:
        """The directory's identity (device, inode): two spellings of one directory are one lock."""
        st = os.stat(self.directory)
        return st.st_dev, st.st_ino

    def acquire(self) -> None:
        """Takes the lock, or raises OutputLockedError naming its owner (a stale one is taken over)."""
        if self._held:
            raise RuntimeError(f"this OutputLock on {self.directory} is already acquired")
        if self.create:
            self.directory.mkdir(parents=True, exist_ok=True)
        elif not self.directory.is_dir():
            raise MissingPathError(f"{self.directory} not found (nothing to write into)")
        key = self._key
        with _HELD_GUARD:
            held = _HELD.get(key)
            if held is not None and held.pid == os.getpid():
                if held.thread != threading.get_ident():
                    raise OutputLockedError(
                        f"{self.directory} is being written by another thread of this process (pid "
                        f"{os.getpid()}): wait for it to finish, or write to another directory."
                    )
                held.depth += 1
                self._held = True
                self._key_held = key
                return
            token = secrets.token_hex(8)
            self._create(token)
            _HELD[key] = _Held(token)
            self._key_held = key
            self._held = True
        if self.clean:
            remove_temp_files(self.directory, self.what)

    def release(self) -> None:
        """Gives the lock up; the file is removed by the outermost holder, and only if it is still ours."""
        if not self._held:
            return
        self._held = False
        with _HELD_GUARD:
            held = _HELD.get(self._key_held)
            if held is None or held.pid != os.getpid():
                return
            held.depth -= 1
            if held.depth > 0:
                return
            del _HELD[self._key_held]
        owner = self._read()
        if owner is not None and owner.get("token") == held.token:
            self.path.unlink(missing_ok=True)
        else:
            log.warning(
                "[%s] the lock %s was no longer this process's when it finished (removed or replaced by "
                "hand?); another writer may have written %s at the same time.",
                self.what,
                self.path,
                self.directory,
            )

    def _record(self, token: str) -> dict[str, Any]:
        return {
            "pid": os.getpid(),
            "host": socket.gethostname(),
            "what": self.what,
            "command": " ".join([Path(sys.argv[0]).name, *sys.argv[1:]]) if sys.argv else "",
            "started": datetime.datetime.now().astimezone().isoformat(timespec="seconds"),
            "boot_id": _boot_id(),
            "pid_start": _pid_start(os.getpid()),
            "token": token,
        }

    def _create(self, token: str) -> None:
        data = json.dumps(self._record(token), indent=2).encode()
        for _ in range(3):  # a stale lock is broken at most a couple of times before we get it
            try:
                fd = os.open(self.path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
            except FileExistsError:
                raw = self._read_raw()
                if raw is None:  # removed between our attempt and the read: try again
                    continue
                owner = self._parse(raw)
                reason = self._stale_reason(owner)
                if reason is None:
                    raise OutputLockedError(self._locked_message(owner)) from None
                log.warning(
                    "[%s] %s: taking over the stale lock %s (owner: %s)",
                    self.what,
                    reason,
                    self.path,
                    _describe(owner),
                )
                self._break(raw)
                continue
            except PermissionError as e:
                raise PermissionError(
                    f"cannot create the lock {self.path} ({e.strerror}): writing into {self.directory} needs "
                    "write access to it."
                ) from None
            try:
                with os.fdopen(fd, "wb") as f:
                    f.write(data)
            except BaseException:  # e.g. a full disk: an empty lock file would block every later writer
                self.path.unlink(missing_ok=True)
                raise
            return
        raise OutputLockedError(
            f"{self.directory}: the lock {self.path} kept reappearing while its stale owner was being cleared "
            "(several writers are starting at once?): wait for them, or write to another directory."
        )

    def _read_raw(self) -> bytes | None:
        import time

        for i in range(20):  # the owner writes its record right after creating the file
            try:
                raw = self.path.read_bytes()
            except FileNotFoundError:
                return None
            if self._parse(raw) is not None:
                return raw
            time.sleep(0.01 * (i + 1))
        raise OutputLockedError(
            f"{self.directory} is locked by {self.path}, which cannot be read (a writer died while creating "
            f"it?). If no motvla process is writing {self.directory}, remove {self.path} by hand."
        )

    @staticmethod
    def _parse(raw: bytes) -> dict[str, Any] | None:
        try:
            owner = json.loads(raw)
        except ValueError:
            return None
        return owner if isinstance(owner, dict) and isinstance(owner.get("pid"), int) else None

    def _read(self) -> dict[str, Any] | None:
        try:
            return self._parse(self.path.read_bytes())
        except FileNotFoundError:
            return None

    def _stale_reason(self, owner: dict[str, Any]) -> str | None:
        """Why the lock's owner is known to be gone (None: it may be alive)."""
        if owner.get("host") != socket.gethostname():
            return None
        pid = owner["pid"]
        boot = _boot_id()
        if owner.get("boot_id") and boot and owner["boot_id"] != boot:
            return f"the owner (pid {pid}) ran before this host rebooted"
        if pid == os.getpid():  # not in _HELD: an earlier process with our pid
            return f"the owner (pid {pid}, this process's pid) is an earlier process that has exited"
        if not pid_alive(pid):
            return f"the owner (pid {pid}) has exited"
        start = _pid_start(pid)
        if owner.get("pid_start") and start and owner["pid_start"] != start:
            return f"the owner (pid {pid}) has exited (the pid now belongs to another process)"
        return None

    def _break(self, raw: bytes) -> None:
        """Removes the stale lock whose content is ``raw``, but not a fresh lock another writer made after it.

        The lock is renamed aside first (atomic) and its content compared: if another writer broke the stale
        lock and created its own in the meantime, that one is put back.
        """
        aside = self.path.with_name(f"{LOCK_NAME}.stale-{os.getpid()}-{secrets.token_hex(4)}")
        try:
            os.rename(self.path, aside)
        except FileNotFoundError:
            return
        try:
            if aside.read_bytes() != raw:
                with contextlib.suppress(OSError):  # a third writer made one meanwhile: it stands
                    os.link(aside, self.path)
        finally:
            aside.unlink(missing_ok=True)

    def _locked_message(self, owner: dict[str, Any]) -> str:
        msg = (
            f"{self.directory} is being written by another motvla process ({_describe(owner)}); two writers "
            "into one directory replace each other's files. Wait for it to finish, or write to another "
            "directory."
        )
        if owner.get("host") != socket.gethostname():
            return msg + (
                f" The lock was taken on another host, so it is never cleared automatically from here: if "
                f"that process is no longer running, remove {self.path} by hand."
            )
        return msg + " (A lock whose owner has exited is cleared automatically.)"


# ---------------------------------------------------------------------- replacing a directory whole

T = TypeVar("T")


def _entries(d: Path) -> list[str]:
    """What a directory holds besides motvla's lock and hidden temporary files (``.<name>.tmp-<pid>-<hex>``; a
    user's ``notes.tmp`` counts: replacing the directory would delete it)."""
    if not d.is_dir():
        return []
    return sorted(e for e in os.listdir(d) if e != LOCK_NAME and not (e.startswith(".") and TEMP_RE.match(e)))


def replace_dir(out: str | os.PathLike, build: Callable[[Path], T], what: str, is_ours: Callable[[Path], bool],
                ours: tuple[str, ...] | None = None) -> tuple[T, str]:  # fmt: skip
    """Writes ``out`` whole: ``build(tmp)`` fills a new directory beside it (same parent, so the rename is atomic),
    which then takes ``out``'s place; a reader sees the old directory or the new one, never a mix, and a failed
    build leaves ``out`` as it was.

    ``out`` may be missing, empty, or an earlier output of the same command (``is_ours(out)``, holding only the
    names ``ours`` when those are given), which is replaced. Any other non-empty directory is refused: it may hold someone's files.
    ``out`` is locked (:class:`~motvla.core.files.OutputLock`) from the check to the swap; the lock file is linked into
    the new directory before the swap, so the lock stands throughout. Returns ``build``'s result and a note saying
    which it was (new, replaced).
    """
    out = Path(out)
    if out.resolve().parent == out.resolve():
        raise ConfigError(f"--out {out} is a file-system root; write into a directory below it")
    if out.is_symlink():  # the directory it points to is replaced, not the link
        out = out.resolve()
    if Path.cwd().resolve().is_relative_to(out.resolve()):
        raise ConfigError(
            f"--out {out} is or contains the current directory {Path.cwd()}, which replacing it would "
            "delete from under this shell: run from elsewhere, or pass another --out"
        )
    if out.exists() and not out.is_dir():
        raise ConfigError(f"--out {out} is a file; pass a directory (new, or an earlier output)")
    created = not out.exists()
    try:
        return _swap_in(out, build, what, ours, is_ours, created)
    except BaseException:
        if created:  # the directory the lock made, now empty: left as it was, absent
            with contextlib.suppress(OSError):
                out.rmdir()
        raise


def _swap_in(out: Path, build: Callable[[Path], T], what: str, ours: tuple[str, ...] | None,
             is_ours: Callable[[Path], bool], created: bool) -> tuple[T, str]:  # fmt: skip
    lock = OutputLock(out, what=what)
    with lock:
        held = _entries(out)
        if held and not ((ours is None or set(held) <= set(ours)) and is_ours(out)):
            foreign = [e for e in held if ours is not None and e not in ours] or held
            raise ConfigError(
                f"--out {out} is not empty and is not an earlier output of {what} (it holds "
                f"{', '.join(foreign[:5])}{' ...' if len(foreign) > 5 else ''}); {what} replaces only its own "
                f"earlier output and never writes beside other files: pass a new or empty directory, or remove {out}"
            )
        _remove_stale_builds(out, what)
        tmp = temp_path(out)
        tmp.mkdir()
        try:
            result = build(tmp)
            try:
                os.link(lock.path, tmp / LOCK_NAME)
            except OSError:  # a file system without hard links: a copy holds the same token
                shutil.copyfile(lock.path, tmp / LOCK_NAME)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        trash = temp_path(out)
        os.rename(out, trash)
        try:
            os.rename(tmp, out)
        except OSError as e:
            # out reappeared between the two renames: only a writer that ignores the lock does that
            raise OSError(
                f"{out} reappeared while it was being replaced ({e}); the new output is in {tmp}, the "
                f"earlier one in {trash}: move the one you want to {out}"
            ) from e
        shutil.rmtree(trash, ignore_errors=True)
    note = "new directory" if created else "written into the empty directory" if not held else "replaced the earlier output whole"  # fmt: skip
    return result, note


def _remove_stale_builds(out: Path, what: str) -> None:
    """The temporary directories a killed writer of ``out`` left beside it (``.<name>.tmp-<pid>-<hex>``): with
    ``out`` locked no live writer owns one."""
    prefix = f".{out.name}.tmp-"
    for e in os.scandir(out.parent):
        if e.name.startswith(prefix) and TEMP_RE.match(e.name) and e.is_dir(follow_symlinks=False):
            log.warning("[%s] removing %s, left by an earlier run that was killed", what, e.path)
            shutil.rmtree(e.path, ignore_errors=True)
