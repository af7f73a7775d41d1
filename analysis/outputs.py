"""Write analysis outputs atomically, including the planner-format utility table."""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from dataclasses import replace
from datetime import UTC, datetime
from pathlib import Path
from types import MappingProxyType
from typing import Any

import pandas as pd

from planner.common.files import atomic_write_text
from planner.utilities import Provenance, UtilityTable, load_utilities, save_utilities

#: Where a utility-table entry comes from: rated in this study, or from the base table.
MEASURED, CARRIED_OVER = "measured", "carried_over"
EntryKey = tuple[str, str, int]


@contextmanager
def staged_dir(out: Path) -> Iterator[Path]:
    """Yield a temp folder beside `out`; on success move its files into `out`."""
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    stage = Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=out.parent))
    try:
        yield stage
        if not out.exists():
            # mkdtemp makes the folder 0700; the results folder follows the umask instead.
            umask = os.umask(0)
            os.umask(umask)
            stage.chmod(0o777 & ~umask)
            stage.rename(out)
            return
        for item in stage.iterdir():
            os.replace(item, out / item.name)
    finally:
        shutil.rmtree(stage, ignore_errors=True)


def write_json(path: Path, data: Any) -> None:
    """Write indented standard JSON (no NaN) atomically, with a trailing newline."""
    atomic_write_text(path, json.dumps(data, indent=2, allow_nan=False) + "\n")


def build_utility_table(
    utilities: pd.DataFrame,
    source: str,
    participants: int,
    base: UtilityTable | None = None,
    value_column: str = "mean",
    simulated_participants: int = 0,
) -> UtilityTable:
    """Return the planner-format table of the measured utilities, unrated ones from `base`.

    `simulated_participants` is how many of the participants whose answers went in were
    bots; the provenance says so, and the planner refuses to install such a table unless
    told to.
    """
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
                             "estimate": value_column,
                             "simulated": simulated_participants > 0,
                             "simulated_participants": int(simulated_participants)}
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
    table = UtilityTable(provenance, MappingProxyType(frozen))
    return replace(table, sources=MappingProxyType(
        entry_sources(table, utilities, value_column)))


def entry_sources(
    table: UtilityTable, utilities: pd.DataFrame, value_column: str = "mean"
) -> dict[EntryKey, str]:
    """Return measured or carried_over for every entry of a table built from `utilities`."""
    rated = {
        (str(p), str(e), int(r))
        for p, e, r, v in zip(utilities["property"], utilities["element"],
                              utilities["repetitions"], utilities[value_column], strict=True)
        if not pd.isna(v)
    }
    return {
        (prop, element, k + 1): MEASURED if (prop, element, k + 1) in rated else CARRIED_OVER
        for prop, row in table.rows.items() for element, values in row.items()
        for k, value in enumerate(values) if value is not None
    }


def write_utility_table(
    table: UtilityTable, path: Path, sources: Mapping[EntryKey, str] | None = None
) -> None:
    """Save the table with the planner's writer (entries say their source); check it loads."""
    if sources is not None:
        table = replace(table, sources=MappingProxyType(dict(sources)))
    save_utilities(table, path)
    load_utilities(path)
