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
    load_catalogue,
    read_json,
)
from planner.common.files import atomic_write_text, did_you_mean, write_json
from planner.common.instance import DATA_DIR, instance_dir
from planner.common.method import RATING_MAX, RATING_MIN

TABLE2_PATH = DATA_DIR / "utilities" / "table2.json"
KIND = "propcomm.utilities"
ACTIVE = "active"
#: Ratings run from -3 (hindered recognition) to +3 (helped), so a mean lies in between.
RATING_RANGE = (float(RATING_MIN), float(RATING_MAX))
#: Where an entry of a study's table comes from: measured in it, or kept from the base table.
SOURCES = ("measured", "carried_over")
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

    @property
    def simulated(self) -> bool:
        """Return whether simulated participants' answers went into the table."""
        return self.extra.get("simulated") is True

    @property
    def simulated_participants(self) -> int:
        """Return how many simulated participants' answers went into the table."""
        value = self.extra.get("simulated_participants")
        return value if isinstance(value, int) else 0


@dataclass(frozen=True)
class UtilityTable:
    """Utilities per property and element; index k-1 holds k repetitions (None: unrated)."""

    provenance: Provenance
    rows: Mapping[str, Mapping[str, tuple[float | None, ...]]]
    path: Path | None = None
    #: (property, element, repetitions) -> "measured" | "carried_over", for entries that say.
    sources: Mapping[tuple[str, str, int], str] = field(
        default_factory=lambda: MappingProxyType({}))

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

    def source(self, property: str, element: str, repetitions: int = 1) -> str | None:
        """Return where an entry comes from ("measured", "carried_over"), if the table says."""
        return self.sources.get((property, element, repetitions))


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
    if "simulated" in extra and not isinstance(extra["simulated"], bool):
        raise _fail(path, "field 'provenance.simulated'",
                    f"must be true or false, got {json.dumps(extra['simulated'])}")
    count = extra.get("simulated_participants")
    if "simulated_participants" in extra and (
            not isinstance(count, int) or isinstance(count, bool) or count < 0):
        raise _fail(path, "field 'provenance.simulated_participants'",
                    f"must be a whole number >= 0, got {json.dumps(count)}")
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
    sources: dict[tuple[str, str, int], str] = {}
    slots_per_element = catalogue.max_repetitions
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
        slots = rows.setdefault(prop, {}).setdefault(motion.name,
                                                     [None] * slots_per_element)
        if slots[reps - 1] is not None:
            raise _fail(path, where, f"duplicate entry for {prop!r}, {motion.name!r}, "
                        f"{reps} repetitions")
        slots[reps - 1] = value
        if "source" in raw:
            if raw["source"] not in SOURCES:
                raise _fail(path, f"{where}, field 'source'", f"must be one of "
                            f"{list(SOURCES)}, got {json.dumps(raw['source'])}")
            sources[(prop, motion.name, reps)] = raw["source"]
    for prop_rows in rows.values():
        # Defaults are what a sequence falls back on, so every property has them.
        for name in catalogue.default_sequence:
            prop_rows.setdefault(name, [0.0] + [None] * (slots_per_element - 1))
    frozen = {p: MappingProxyType({e: tuple(v) for e, v in r.items()})
              for p, r in rows.items()}
    return UtilityTable(provenance, MappingProxyType(frozen), path,
                        MappingProxyType(sources))


def utilities_to_dict(table: UtilityTable) -> dict[str, Any]:
    """Return the JSON form of `table`."""
    entries = []
    for p, row in table.rows.items():
        for e, values in row.items():
            for k, v in enumerate(values):
                if v is None:
                    continue
                entry: dict[str, Any] = {"property": p, "element": e, "repetitions": k + 1,
                                         "utility": v}
                source = table.source(p, e, k + 1)
                if source is not None:
                    entry["source"] = source
                entries.append(entry)
    return {"schema_version": SCHEMA_VERSION, "kind": KIND,
            "provenance": table.provenance.to_dict(), "utilities": entries}


def save_utilities(table: UtilityTable, path: Path | str) -> Path:
    """Write `table` as JSON atomically and return the path."""
    return write_json(path, utilities_to_dict(table))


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


def install_utilities(path: Path | str, allow_simulated: bool = False) -> Path:
    """Check a table, copy it in as the next version and make it active.

    A table derived from simulated participants is refused unless `allow_simulated`.
    """
    source = Path(path).resolve()
    table = load_utilities(source)
    if table.provenance.simulated and not allow_simulated:
        raise UtilityError(
            f"{source}: this table comes from simulated participants (provenance.simulated "
            f"is true; {table.provenance.simulated_participants} simulated participant(s)). "
            f"Nothing was installed; install it anyway with --allow-simulated "
            f"(Python: allow_simulated=True).")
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
                                      MappingProxyType(extra)), table.rows, target,
                           table.sources)
    save_utilities(stamped, target)
    atomic_write_text(utilities_dir() / ACTIVE, target.name + "\n")
    return target

