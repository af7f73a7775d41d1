"""Locate the instance folder that holds generated state (databases, clips, caches)."""

from __future__ import annotations

import contextlib
import os
from pathlib import Path

#: Folder of data shipped with the planner (catalogue, published utilities, timings).
DATA_DIR = Path(__file__).resolve().parents[1] / "data"
#: The instance holds participant tokens, password hashes and the secret key: owner only.
PRIVATE_DIR_MODE = 0o700
PRIVATE_FILE_MODE = 0o600


def instance_dir(create: bool = True) -> Path:
    """Return the instance folder from PROPCOMM_INSTANCE (default ./instance), owner-only."""
    path = Path(os.environ.get("PROPCOMM_INSTANCE", "instance")).resolve()
    if create:
        path.mkdir(mode=PRIVATE_DIR_MODE, parents=True, exist_ok=True)
        restrict_mode(path, PRIVATE_DIR_MODE)
    return path


def private_file(path: Path) -> Path:
    """Create the file if missing, readable and writable by its owner only; return it."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with contextlib.suppress(FileExistsError):
        os.close(os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, PRIVATE_FILE_MODE))
    restrict_mode(path, PRIVATE_FILE_MODE)
    return path


def restrict_mode(path: Path, mode: int) -> None:
    """Take group and other permissions away from a path this user owns."""
    try:
        info = path.stat()
        if info.st_uid == os.getuid() and info.st_mode & 0o777 != mode:
            path.chmod(mode)
    except OSError:
        pass  # not ours, or on a file system without modes: leave it as it is
