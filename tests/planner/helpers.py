"""Helpers shared by the planner tests: edited copies of the packaged data files."""

from __future__ import annotations

import copy
import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

from planner.catalogue import CATALOGUE_PATH
from planner.timings import TIMINGS_PATH
from planner.utilities import TABLE2_PATH

SOURCES = {"catalogue": CATALOGUE_PATH, "timings": TIMINGS_PATH, "utilities": TABLE2_PATH}


def edited(tmp_path: Path, which: str, edit: Callable[[dict[str, Any]], object]) -> Path:
    """Write a copy of a packaged data file after applying `edit` to its JSON."""
    data = copy.deepcopy(json.loads(SOURCES[which].read_text(encoding="utf-8")))
    edit(data)
    path = tmp_path / f"{which}.json"
    path.write_text(json.dumps(data), encoding="utf-8")
    return path
