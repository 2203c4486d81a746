"""Crash-safe file writes: the one place where jaxact makes temporary files, fsyncs and renames.

```python
atomic_write_json(path, payload)          # also atomic_write_bytes / atomic_write_text / atomic_write(path, write)
transaction = FileTransaction(root, journal_dir)
transaction.stage(root / "data/file.parquet", lambda tmp: pq.write_table(table, tmp))
transaction.delete(root / "old.parquet")
transaction.commit()                      # the last staged file's rename is the commit point
recover(root, journal_dir)                # after a crash: "rolled back", "completed" or None
```

An atomic write puts the new bytes in a hidden temporary file beside the target (``.<name>.<random>.tmp``, so that
no ``*.parquet`` / ``*.json`` glob sees it), fsyncs it, renames it over the target (``os.replace``, atomic on
POSIX and Windows) and fsyncs the folder, so the target holds the old bytes or the new ones, whatever happens.

A :class:`FileTransaction` changes several files as one. Before anything is renamed it hard-links every file it
will replace or delete into ``journal_dir`` (a copy where hard links are not supported) and writes
``journal.json`` there; then it deletes, then renames the staged files into place in order. The rename of the last
staged file is the commit: :func:`recover` finds the journal of a process that died part way, and either finishes
(that file is the staged one: it holds the staged file's inode) or restores every backed-up file and removes every
file the transaction added. Every step goes through :func:`write_new`, :func:`replace`, :func:`link`,
:func:`remove` and :func:`remove_tree`, so a test can stop the process at each one.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

JOURNAL_NAME = "journal.json"
_JOURNAL_FORMAT = 1


# ------------------------------------------------------------------------------------------------------------
# The file operations (everything that changes the disk goes through these five).
# ------------------------------------------------------------------------------------------------------------


def write_new(path: str | os.PathLike, write: Callable[[Path], None], *, sync: bool = True) -> Path:
    """Call ``write(tmp)`` on a new hidden temporary file beside ``path``, fsync it and return it (not renamed).

    The file is mode 0644 (not mkstemp's 0600). On any error the temporary file is removed and the error raised.
    ``sync=False`` skips the fsync (a scratch file that is read, never renamed into place).
    """
    path = Path(path)
    _make_folders(path.parent)
    fd, name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    tmp = Path(name)
    try:
        write(tmp)
        os.chmod(tmp, 0o644)
        if sync:
            fsync_file(tmp)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return tmp


def replace(src: str | os.PathLike, dst: str | os.PathLike, *, sync: bool = True) -> None:
    """Rename ``src`` over ``dst`` (atomic) and fsync ``dst``'s folder (``sync=False``: the caller syncs it later)."""
    dst = Path(dst)
    _make_folders(dst.parent)
    os.replace(src, dst)
    if sync:
        fsync_folder(dst.parent)


def link(src: str | os.PathLike, dst: str | os.PathLike) -> None:
    """Make ``dst`` a second name of ``src`` (a hard link; a synced copy where the file system has none).

    The new name is durable once its folder is synced (the caller's next :func:`replace` there does it).
    """
    dst = Path(dst)
    _make_folders(dst.parent)
    try:
        os.link(src, dst)
    except OSError:
        shutil.copyfile(src, dst)
        fsync_file(dst)


def remove(path: str | os.PathLike, *, sync: bool = True) -> None:
    """Delete the file ``path`` if it exists and fsync its folder (``sync=False``: the caller syncs it later)."""
    path = Path(path)
    try:
        path.unlink()
    except FileNotFoundError:
        return
    if sync:
        fsync_folder(path.parent)


def remove_tree(path: str | os.PathLike) -> None:
    """Delete the folder ``path`` and everything in it, if it exists."""
    path = Path(path)
    if path.is_dir():
        shutil.rmtree(path)


# ------------------------------------------------------------------------------------------------------------
# Atomic writes of one file.
# ------------------------------------------------------------------------------------------------------------


def atomic_write(path: str | os.PathLike, write: Callable[[Path], None]) -> Path:
    """Write ``path`` through ``write(tmp)`` on a temporary file renamed over it; ``path`` is old or new, never partial."""
    path = Path(path)
    replace(write_new(path, write), path)
    return path


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> Path:
    return atomic_write(path, lambda tmp: tmp.write_bytes(data))


def atomic_write_text(path: str | os.PathLike, text: str, encoding: str = "utf-8") -> Path:
    return atomic_write(path, lambda tmp: tmp.write_text(text, encoding=encoding))


def dump_json(path: str | os.PathLike, payload: Any, indent: int = 4) -> None:
    """LeRobot's ``write_json``: ``json.dump(indent=4, ensure_ascii=False)``, UTF-8 (not atomic by itself)."""
    with open(path, "w", encoding="utf-8") as handle:
        json.dump(payload, handle, indent=indent, ensure_ascii=False)


def atomic_write_json(path: str | os.PathLike, payload: Any, indent: int = 4) -> Path:
    """``payload`` as LeRobot writes JSON (``indent=4, ensure_ascii=False``, UTF-8), atomically."""
    return atomic_write(path, lambda tmp: dump_json(tmp, payload, indent))


# ------------------------------------------------------------------------------------------------------------
# Several files as one change.
# ------------------------------------------------------------------------------------------------------------


class FileTransaction:
    """New contents for several files under ``root``, deletions, and one commit (see the module docstring).

    ``stage`` writes each new file at once (a temporary file beside its target); nothing visible changes until
    :meth:`commit`. :meth:`abort` removes the staged files. ``journal_dir`` must not exist yet.
    """

    def __init__(self, root: str | os.PathLike, journal_dir: str | os.PathLike):
        self.root = Path(root)
        self.journal_dir = Path(journal_dir)
        self._installs: list[tuple[Path, Path]] = []  # (temporary file, target), in rename order
        self._deletes: list[Path] = []
        self._done = False

    @property
    def staged(self) -> list[tuple[Path, Path]]:
        return list(self._installs)

    def stage(self, path: str | os.PathLike, write: Callable[[Path], None]) -> Path:
        """Write the new content of ``path`` (renamed into place by :meth:`commit`, in staging order); returns the
        temporary file."""
        path = Path(path)
        tmp = write_new(path, write)
        self._installs.append((tmp, path))
        return tmp

    def stage_file(self, tmp: str | os.PathLike, path: str | os.PathLike) -> None:
        """Install an already written (and synced) file ``tmp`` as ``path``; ``tmp`` belongs to the transaction."""
        self._installs.append((Path(tmp), Path(path)))

    def delete(self, path: str | os.PathLike) -> None:
        """Delete ``path`` with the commit (before any staged file is renamed)."""
        self._deletes.append(Path(path))

    def abort(self) -> None:
        """Drop the staged files; nothing of ``root`` has changed."""
        for tmp, _ in self._installs:
            tmp.unlink(missing_ok=True)
        self._installs.clear()
        self._deletes.clear()
        self._done = True

    def commit(self) -> None:
        """Back up, journal, delete, rename (the last staged file last), then drop the journal and the backups.

        A failure before the journal is written leaves ``root`` as it was (the staged files are removed). A failure
        after it leaves the journal for :func:`recover` and raises.
        """
        if self._done:
            raise RuntimeError("FileTransaction.commit: this transaction is already committed or aborted")
        self._done = True
        if self.journal_dir.exists():
            self.abort()
            raise FileExistsError(f"{self.journal_dir}: a journal folder is there already; run recover() first")
        try:
            backups: list[tuple[str, str]] = []
            targets = [*self._deletes, *(path for _, path in self._installs)]
            for path in dict.fromkeys(targets):
                if path.exists():
                    name = f"backup-{len(backups):04d}"
                    link(path, self.journal_dir / name)
                    backups.append((self._relative(path), name))
            commit = None  # deletions alone: a journal left behind always rolls back
            if self._installs:
                stat = os.stat(self._installs[-1][0])
                commit = {"path": self._relative(self._installs[-1][1]), "inode": stat.st_ino,
                          "device": stat.st_dev, "size": stat.st_size}
            journal = {
                "format": _JOURNAL_FORMAT,
                "backups": backups,
                "deletes": [self._relative(p) for p in self._deletes],
                "installs": [(self._relative(tmp), self._relative(path)) for tmp, path in self._installs],
                "commit": commit,
            }
            atomic_write_json(self.journal_dir / JOURNAL_NAME, journal)
        except BaseException:
            for tmp, _ in self._installs:
                tmp.unlink(missing_ok=True)
            shutil.rmtree(self.journal_dir, ignore_errors=True)
            raise
        # Every deletion and rename before the commit rename is made durable first (one fsync per folder).
        before, last = (self._installs[:-1], self._installs[-1:]) if self._installs else ([], [])
        for path in self._deletes:
            remove(path, sync=False)
        for tmp, path in before:
            replace(tmp, path, sync=False)
        for folder in dict.fromkeys(p.parent for p in [*self._deletes, *(path for _, path in before)]):
            fsync_folder(folder)
        for tmp, path in last:
            replace(tmp, path)
        remove(self.journal_dir / JOURNAL_NAME, sync=False)
        remove_tree(self.journal_dir)

    def _relative(self, path: Path) -> str:
        return Path(os.path.relpath(path, self.root)).as_posix()


def pending_journal(journal_dir: str | os.PathLike) -> Path | None:
    """The journal a transaction left in ``journal_dir`` when its process died mid-commit, if any."""
    path = Path(journal_dir) / JOURNAL_NAME
    return path if path.is_file() else None


def recover(root: str | os.PathLike, journal_dir: str | os.PathLike) -> str | None:
    """Finish or undo the transaction whose process died part way; returns "completed", "rolled back" or None.

    None: there was no journal (a transaction that died before writing it changed nothing; its backups, if any,
    are removed). "completed": the commit rename had happened, the journal and backups are removed. "rolled back":
    every backed-up file is restored, every added file and leftover temporary file removed. Safe to call again if
    it is interrupted itself.
    """
    root, journal_dir = Path(root), Path(journal_dir)
    journal_path = pending_journal(journal_dir)
    if journal_path is None:
        remove_tree(journal_dir)
        return None
    try:
        journal = json.loads(journal_path.read_text(encoding="utf-8"))
        backups = [(root / path, journal_dir / name) for path, name in journal["backups"]]
        installs = [(root / tmp, root / path) for tmp, path in journal["installs"]]
        commit = journal["commit"]
    except (OSError, ValueError, KeyError, TypeError) as error:
        raise ValueError(f"{journal_path}: not a readable file-transaction journal ({error!r}); the files it lists "
                         "cannot be restored automatically") from error
    try:
        stat = os.stat(root / commit["path"])
        committed = (stat.st_ino, stat.st_dev, stat.st_size) == (commit["inode"], commit["device"], commit["size"])
    except (FileNotFoundError, TypeError):  # TypeError: no commit file (deletions only)
        committed = False
    if committed:
        remove(journal_path)
        remove_tree(journal_dir)
        return "completed"
    backed_up = {path for path, _ in backups}
    for tmp, path in installs:
        remove(tmp)
        if path not in backed_up:
            remove(path)
    for path, backup in backups:
        if backup.exists():
            replace(backup, path)
    remove(journal_path)
    remove_tree(journal_dir)
    return "rolled back"


# ------------------------------------------------------------------------------------------------------------


def fsync_file(path: str | os.PathLike) -> None:
    """Flush a file's bytes to the disk (so that they survive a power loss, not only a process death)."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def fsync_folder(path: str | os.PathLike) -> None:
    """fsync a folder so that renames and new names in it survive a power loss (not possible on Windows)."""
    if os.name == "nt":
        return
    try:
        fd = os.open(path, os.O_RDONLY)
    except FileNotFoundError:
        return
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _make_folders(path: Path) -> None:
    """Create ``path`` and missing parents, fsyncing each new folder's parent."""
    if path.is_dir():
        return
    missing = []
    while not path.is_dir():
        missing.append(path)
        path = path.parent
    for folder in reversed(missing):
        folder.mkdir(exist_ok=True)
        fsync_folder(folder.parent)


__all__ = [
    "FileTransaction",
    "atomic_write",
    "atomic_write_bytes",
    "atomic_write_json",
    "atomic_write_text",
    "dump_json",
    "fsync_file",
    "fsync_folder",
    "link",
    "pending_journal",
    "recover",
    "remove",
    "remove_tree",
    "replace",
    "write_new",
]
