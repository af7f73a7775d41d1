"""Write analysis outputs atomically, including the planner-format utility table."""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from datetime import UTC, datetime
from pathlib import Path
from types import MappingProxyType
from typing import Any

import pandas as pd

from planner.utilities import Provenance, UtilityTable, load_utilities, save_utilities


@contextmanager
def staged_dir(out: Path) -> Iterator[Path]:
    """Yield a temp folder beside `out`; on success move its files into `out`."""
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    stage = Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=out.parent))
    try:
        yield stage
        if not out.exists():
            stage.rename(out)
            return
        for item in stage.iterdir():
            os.replace(item, out / item.name)
    finally:
        shutil.rmtree(stage, ignore_errors=True)


def write_json(path: Path, data: Any) -> None:
    """Write indented JSON with a trailing newline."""
    path.write_text(json.dumps(data, indent=2, allow_nan=False) + "\n", encoding="utf-8")


def build_utility_table(
    utilities: pd.DataFrame,
    source: str,
    participants: int,
    base: UtilityTable | None = None,
    value_column: str = "mean",
) -> UtilityTable:
    """Return the planner-format table of the measured utilities, unrated ones from `base`."""
    rows: dict[str, dict[str, list[float | None]]] = {}
    if base is not None:
        for prop, elements in base.rows.items():
            rows[prop] = {e: list(v) for e, v in elements.items()}
    carried = sum(v is not None for r in rows.values() for vals in r.values() for v in vals)
    measured = 0
    for prop, element, reps, value in zip(
        utilities["property"], utilities["element"], utilities["repetitions"],
        utilities[value_column], strict=True,
    ):
        if pd.isna(value):
            continue
        slots = rows.setdefault(str(prop), {}).setdefault(str(element), [None] * 4)
        if slots[int(reps) - 1] is not None:
            carried -= 1
        slots[int(reps) - 1] = round(float(value), 4)
        measured += 1
    extra: dict[str, Any] = {"measured_entries": measured, "carried_over_entries": carried,
                             "estimate": value_column}
    if base is not None:
        extra["base"] = base.source_label
    provenance = Provenance(
        source=source,
        date=datetime.now(UTC).date().isoformat(),
        n=int(participants),
        method="mean rating" if value_column == "mean" else f"{value_column} (MixedLM)",
        extra=MappingProxyType(extra),
    )
    frozen = {p: MappingProxyType({e: tuple(v) for e, v in r.items()}) for p, r in rows.items()}
    return UtilityTable(provenance, MappingProxyType(frozen))


def write_utility_table(table: UtilityTable, path: Path) -> None:
    """Save the table with the planner's writer and check it loads back."""
    save_utilities(table, path)
    load_utilities(path)


def write_csv(frame: pd.DataFrame, path: Path, **kwargs: Any) -> None:
    """Write a CSV keeping floats at full (round-trip) precision."""
    frame.to_csv(path, **kwargs)


