"""Load, save and install utility tables: property x key element x repetitions -> utility."""

from __future__ import annotations

import json
import math
import re
from collections.abc import Mapping
from dataclasses import dataclass, field
from datetime import UTC, date, datetime
from pathlib import Path
from types import MappingProxyType
from typing import Any

from planner.catalogue import (
    SCHEMA_VERSION,
    Catalogue,
    CatalogueError,
    did_you_mean,
    load_catalogue,
    read_json,
)
from planner.instance import DATA_DIR, instance_dir

TABLE2_PATH = DATA_DIR / "utilities" / "table2.json"
KIND = "propcomm.utilities"
ACTIVE = "active"
#: Ratings run from -3 (hindered recognition) to +3 (helped), so a mean lies in between.
RATING_RANGE = (-3.0, 3.0)
_INSTALLED = re.compile(r"^(\d{4})-\d{4}-\d{2}-\d{2}\.json$")


class UtilityError(ValueError):
    """A utility table is malformed or lacks the property or element asked for."""


@dataclass(frozen=True)
class Provenance:
    """Where a utility table's numbers come from."""

    source: str
    date: str
    n: int
    method: str
    extra: Mapping[str, Any] = field(default_factory=lambda: MappingProxyType({}))

    def to_dict(self) -> dict[str, Any]:
        """Return the JSON form, extra keys after the four required ones."""
        return {"source": self.source, "date": self.date, "n": self.n,
                "method": self.method, **dict(self.extra)}


@dataclass(frozen=True)
class UtilityTable:
    """Utilities per property and element; index k-1 holds k repetitions (None: unrated)."""

    provenance: Provenance
    rows: Mapping[str, Mapping[str, tuple[float | None, ...]]]
    path: Path | None = None

    @property
    def properties(self) -> tuple[str, ...]:
        """Return the properties in table order."""
        return tuple(self.rows)

    @property
    def source_label(self) -> str:
        """Return 'table2' for the published table, else the file it came from."""
        if self.path is not None and self.path.resolve() == TABLE2_PATH.resolve():
            return "table2"
        return str(self.path) if self.path is not None else self.provenance.source

    def elements(self, property: str) -> Mapping[str, tuple[float | None, ...]]:
        """Return element -> utilities per repetition count for one property."""
        if property not in self.rows:
            raise UtilityError(f"Unknown property {property!r}."
                               + did_you_mean(property, self.rows))
        return self.rows[property]

    def utility(self, property: str, element: str, repetitions: int = 1) -> float:
        """Return the utility of `element` at `repetitions` for `property`."""
        row = self.elements(property)
        if element not in row:
            raise UtilityError(f"No utility for element {element!r} and property "
                               f"{property!r}." + did_you_mean(element, row))
        values = row[element]
        value = values[repetitions - 1] if 1 <= repetitions <= len(values) else None
        if value is None:
            rated = [k + 1 for k, v in enumerate(values) if v is not None]
            raise UtilityError(f"No utility for {element!r} at {repetitions} repetitions "
                               f"for {property!r}; rated counts: {rated}")
        return value


def _fail(path: Path | str, where: str, message: str) -> UtilityError:
    """Return a UtilityError naming file, row and field."""
    return UtilityError(f"{path}: {where}: {message}")


def _provenance(path: Path, raw: Any) -> Provenance:
    """Parse the provenance object."""
    if not isinstance(raw, dict):
        raise _fail(path, "field 'provenance'", "must be an object")
    checks: dict[str, type] = {"source": str, "date": str, "n": int, "method": str}
    for key, kind in checks.items():
        value = raw.get(key)
        if not isinstance(value, kind) or isinstance(value, bool):
            raise _fail(path, f"field 'provenance.{key}'",
                        f"must be {kind.__name__}, got {json.dumps(value)}")
    try:
        date.fromisoformat(raw["date"])
    except ValueError:
        raise _fail(path, "field 'provenance.date'",
                    f"must be YYYY-MM-DD, got {raw['date']!r}") from None
    extra = {k: v for k, v in raw.items() if k not in checks}
    return Provenance(raw["source"], raw["date"], raw["n"], raw["method"],
                      MappingProxyType(extra))


def load_utilities(path: Path | str | None = None,
                   catalogue: Catalogue | None = None) -> UtilityTable:
    """Load a utility table: `path`, else the active installed one, else Table II."""
    if path is None:
        path = active_utilities_path() or TABLE2_PATH
    path = Path(path)
    catalogue = catalogue or load_catalogue()
    data = read_json(path, KIND, UtilityError)
    provenance = _provenance(path, data.get("provenance"))
    entries = data.get("utilities")
    if not isinstance(entries, list):
        raise _fail(path, "field 'utilities'", "must be a list")
    rows: dict[str, dict[str, list[float | None]]] = {}
    for i, raw in enumerate(entries):
        where = f"utilities[{i}]"
        if not isinstance(raw, dict):
            raise _fail(path, where, "must be an object")
        for key, kind in (("property", str), ("element", str), ("repetitions", int),
                          ("utility", int | float)):
            value = raw.get(key)
            if not isinstance(value, kind) or isinstance(value, bool):
                raise _fail(path, f"{where}, field {key!r}", f"must be {kind}, "
                            f"got {json.dumps(value)}")
        prop, element, reps, value = (raw["property"], raw["element"], raw["repetitions"],
                                      float(raw["utility"]))
        if not prop.strip():
            raise _fail(path, f"{where}, field 'property'", "must not be empty")
        try:
            motion = catalogue.motion(element)
        except CatalogueError:
            raise _fail(path, f"{where}, field 'element'", f"unknown key element "
                        f"{element!r}." + did_you_mean(element, catalogue.names)) from None
        if not 1 <= reps <= motion.max_repetitions:
            raise _fail(path, f"{where}, field 'repetitions'",
                        f"{motion.name!r} allows 1..{motion.max_repetitions}, got {reps}")
        low, high = RATING_RANGE
        if not (math.isfinite(value) and low <= value <= high):
            raise _fail(path, f"{where}, field 'utility'",
                        f"must be a mean rating in [{low}, {high}], got {value}")
        slots = rows.setdefault(prop, {}).setdefault(motion.name, [None] * 4)
        if slots[reps - 1] is not None:
            raise _fail(path, where, f"duplicate entry for {prop!r}, {motion.name!r}, "
                        f"{reps} repetitions")
        slots[reps - 1] = value
    for prop_rows in rows.values():
        # Defaults are what a sequence falls back on, so every property has them.
        for name in catalogue.default_sequence:
            prop_rows.setdefault(name, [0.0, None, None, None])
    frozen = {p: MappingProxyType({e: tuple(v) for e, v in r.items()})
              for p, r in rows.items()}
    return UtilityTable(provenance, MappingProxyType(frozen), path)


def utilities_to_dict(table: UtilityTable) -> dict[str, Any]:
    """Return the JSON form of `table`."""
    entries = [
        {"property": p, "element": e, "repetitions": k + 1, "utility": v}
        for p, row in table.rows.items() for e, values in row.items()
        for k, v in enumerate(values) if v is not None
    ]
    return {"schema_version": SCHEMA_VERSION, "kind": KIND,
            "provenance": table.provenance.to_dict(), "utilities": entries}


def save_utilities(table: UtilityTable, path: Path | str) -> Path:
    """Write `table` as JSON and return the path."""
    path = Path(path)
    path.write_text(json.dumps(utilities_to_dict(table), indent=2) + "\n", encoding="utf-8")
    return path


def utilities_dir() -> Path:
    """Return the folder of installed utility tables in the instance."""
    return instance_dir() / "utilities"


def active_utilities_path() -> Path | None:
    """Return the installed table the `active` pointer names, or None."""
    pointer = utilities_dir() / ACTIVE
    if not pointer.exists():
        return None
    name = pointer.read_text(encoding="utf-8").strip()
    path = utilities_dir() / name
    if not _INSTALLED.match(name) or not path.exists():
        raise UtilityError(f"{pointer}: names {name!r}, which is not an installed table")
    return path


def installed_utilities() -> list[Path]:
    """Return the installed tables, oldest first."""
    folder = utilities_dir()
    return sorted(p for p in folder.glob("*.json") if _INSTALLED.match(p.name))


def install_utilities(path: Path | str) -> Path:
    """Check a table, copy it in as the next version and make it active."""
    source = Path(path).resolve()
    table = load_utilities(source)
    installed = installed_utilities()
    number = 1 + max((int(_INSTALLED.match(p.name).group(1))  # type: ignore[union-attr]
                      for p in installed), default=0)
    today = datetime.now(UTC).date().isoformat()
    utilities_dir().mkdir(parents=True, exist_ok=True)
    target = utilities_dir() / f"{number:04d}-{today}.json"
    extra = {**dict(table.provenance.extra), "installed_from": str(source),
             "installed_at": datetime.now(UTC).isoformat(timespec="seconds"),
             "version": number}
    stamped = UtilityTable(Provenance(table.provenance.source, table.provenance.date,
                                      table.provenance.n, table.provenance.method,
                                      MappingProxyType(extra)), table.rows, target)
    tmp = target.with_name(target.name + ".tmp")
    save_utilities(stamped, tmp)
    tmp.replace(target)
    pointer = utilities_dir() / ACTIVE
    pointer_tmp = pointer.with_name(ACTIVE + ".tmp")
    pointer_tmp.write_text(target.name + "\n", encoding="utf-8")
    pointer_tmp.replace(pointer)
    return target

