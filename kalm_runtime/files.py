"""Writing a user's files without losing them: every write goes to a temporary file in the same folder and
replaces the target with `os.replace` (atomic on POSIX), so a reader sees the old file or the new one, never half
of one; a write that raises leaves the old file as it was. The previous version is kept beside it as
`<name>.bak` (one generation: the next write replaces the backup).

`refuse_existing` is the check before a command replaces what is there: it names the file, the caller names how
to allow it (`--overwrite`, a node parameter).
"""

from __future__ import annotations

import os
import shutil
import tempfile
from collections.abc import Callable
from pathlib import Path

BACKUP_SUFFIX = ".bak"


class ExistingFileError(FileExistsError):
    """A write would replace a file it was not allowed to replace; the message names the file."""

    def __init__(self, path: Path):
        self.path = Path(path)
        super().__init__(f"{self.path} already exists")


def backup_path(path: Path) -> Path:
    """Where the previous version of `path` is kept."""
    path = Path(path)
    return path.with_name(path.name + BACKUP_SUFFIX)


def refuse_existing(path: Path, allowed: bool) -> None:
    """An ExistingFileError when `path` exists and replacing it is not `allowed`."""
    if Path(path).exists() and not allowed:
        raise ExistingFileError(path)


def atomic_write(path: Path, write: Callable[[Path], object], backup: bool = True) -> Path:
    """Write `path` through `write(temporary)` (a temporary file with the same suffix, in the same folder:
    np.savez, torch.save, cv2.imwrite and matplotlib choose their format by it), keep the previous version as
    `backup_path(path)` when `backup`, then move the new file into place. Returns `path`."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    handle, name = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=f".tmp{path.suffix}", dir=path.parent)
    os.close(handle)
    temporary = Path(name)
    try:
        write(temporary)
        _fsync(temporary)
        if backup and path.is_file():
            _keep_backup(path)
        os.replace(temporary, path)
    finally:
        temporary.unlink(missing_ok=True)
    return path


def atomic_write_text(path: Path, text: str, backup: bool = True) -> Path:
    return atomic_write(path, lambda temporary: temporary.write_text(text), backup)


def _keep_backup(path: Path) -> None:
    """Copy `path` to its backup name, itself through a temporary file: the target stays in place throughout."""
    handle, name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=f"{BACKUP_SUFFIX}.tmp", dir=path.parent)
    os.close(handle)
    try:
        shutil.copy2(path, name)
        os.replace(name, backup_path(path))
    finally:
        Path(name).unlink(missing_ok=True)


def _fsync(path: Path) -> None:
    """The new bytes on disk before the rename makes them the file (a crash then cannot leave it empty)."""
    with open(path, "rb") as handle:
        os.fsync(handle.fileno())
