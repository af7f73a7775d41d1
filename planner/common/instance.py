"""Locate the instance folder that holds generated state (databases, clips, caches)."""

from __future__ import annotations

import os
from pathlib import Path

#: Folder of data shipped with the planner (catalogue, published utilities, timings).
DATA_DIR = Path(__file__).resolve().parents[1] / "data"


def instance_dir(create: bool = True) -> Path:
    """Return the instance folder from PROPCOMM_INSTANCE (default ./instance)."""
    path = Path(os.environ.get("PROPCOMM_INSTANCE", "instance")).resolve()
    if create:
        path.mkdir(parents=True, exist_ok=True)
    return path
