"""Load and validate the study's answers (CSV export or database) for the analyses."""

from __future__ import annotations

from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pandas as pd

from analysis.quality import PolicyError, StudySettings, catch_mask, settings_beside, study_settings
from planner.catalogue import Catalogue, load_catalogue
from planner.common.files import did_you_mean
from planner.common.method import PROPERTIES, RATING_MAX, RATING_MIN
from planner.utilities import TABLE2_PATH, load_utilities

#: The method's eight property categories (planner.common.method.PROPERTIES); the
#: vocabulary adds any further property the published utility table rates.
METHOD_PROPERTIES: tuple[str, ...] = PROPERTIES

RATING_COLUMNS: tuple[str, ...] = ("participant", "property", "element", "repetitions", "rating")
RECOGNITION_COLUMNS: tuple[str, ...] = (
    "participant", "time_ratio", "shown_property", "chosen_property",
)
#: How many offending rows an error message lists before summarising the rest.
_MAX_LISTED = 10


class InputError(ValueError):
    """Raised when answers are malformed; the message names the file, rows and fields."""


@dataclass(frozen=True)
class Vocabulary:
    """Valid property and element names, and which elements are repeatable."""

    properties: tuple[str, ...]
    elements: tuple[str, ...]
    repeatable: frozenset[str]
    max_repetitions: int
    #: The catalogue's property groups; a recognition answer may name one.
    groups: Mapping[str, tuple[str, ...]] = field(default_factory=dict)


def catalogue_groups(catalogue: Catalogue | None = None) -> dict[str, tuple[str, ...]]:
    """Return the catalogue's property groups (empty when it declares none)."""
    catalogue = catalogue or load_catalogue()
    return {str(name): tuple(members) for name, members in catalogue.groups.items()}


def load_vocabulary() -> Vocabulary:
    """Return the valid names from the planner's catalogue and published utility table."""
    catalogue = load_catalogue()
    properties = list(PROPERTIES)
    for name in load_utilities(TABLE2_PATH, catalogue).properties:
        if name not in properties:
            properties.append(name)
    return Vocabulary(
        properties=tuple(properties),
        elements=tuple(m.name for m in catalogue.motions),
        repeatable=frozenset(m.name for m in catalogue.motions if m.repeatable),
        max_repetitions=int(catalogue.max_repetitions),
        groups=catalogue_groups(catalogue),
    )


def _line(index: int) -> int:
    """Return the CSV line number of a data row (line 1 is the header)."""
    return int(index) + 2


def _positions(mask: pd.Series) -> list[int]:
    """Return the row positions where a boolean mask is true."""
    return [i for i, flag in enumerate(mask.tolist()) if flag]


def _rows_message(source: str, what: str, problems: list[str]) -> str:
    """Format one error listing the offending rows."""
    listed = problems[:_MAX_LISTED]
    more = len(problems) - len(listed)
    tail = f"\n  ... and {more} more" if more > 0 else ""
    return f"{source}: {what}:\n  " + "\n  ".join(listed) + tail


def _suggest(name: str, valid: Iterable[str]) -> str:
    """Return a did-you-mean hint for an unknown name (the valid names are listed once)."""
    return did_you_mean(name, valid, list_valid=False)


def _require_columns(df: pd.DataFrame, required: Iterable[str], source: str) -> None:
    """Fail naming every required column the file lacks."""
    missing = [c for c in required if c not in df.columns]
    if missing:
        raise InputError(
            f"{source}: missing column(s) {', '.join(missing)}; "
            f"found {', '.join(map(str, df.columns)) or 'none'}"
        )


def _check_names(
    df: pd.DataFrame, column: str, valid: tuple[str, ...], source: str, errors: list[str],
    skip: pd.Series | None = None,
) -> None:
    """Collect rows whose `column` is not one of `valid` (rows in `skip` are not checked)."""
    skipped = skip.tolist() if skip is not None else [False] * len(df)
    bad = [
        f"line {_line(i)}: {column} {v!r} is unknown.{_suggest(str(v), valid)}"
        for i, v in enumerate(df[column].tolist())
        if v not in valid and not skipped[i]
    ]
    if bad:
        errors.append(_rows_message(source, f"unknown {column}; valid: {', '.join(valid)}", bad))


def _integer_column(
    df: pd.DataFrame, column: str, source: str, errors: list[str],
    optional: pd.Series | None = None,
) -> pd.Series:
    """Parse a column of integers, collecting rows that are missing or not whole numbers."""
    numeric = pd.to_numeric(df[column], errors="coerce").astype("float64")
    bad_mask = numeric.isna() | (numeric.round() != numeric)
    if optional is not None:
        # Rows where the value may be empty (catch trials) fail only if it is not whole.
        bad_mask &= ~(optional & df[column].isna())
    if bad_mask.any():
        raw = df[column].tolist()
        bad = [f"line {_line(i)}: {column} {raw[i]!r}" for i in _positions(bad_mask)]
        errors.append(_rows_message(source, f"{column} must be an integer", bad))
    return numeric


def _check_participants(df: pd.DataFrame, source: str, errors: list[str]) -> None:
    """Collect rows whose participant is empty."""
    missing_pid = df["participant"].isna() | (df["participant"].astype(str).str.strip() == "")
    if missing_pid.any():
        bad = [f"line {_line(i)}: participant is empty" for i in _positions(missing_pid)]
        errors.append(_rows_message(source, "missing participant", bad))


def _check_repetitions(
    df: pd.DataFrame, reps: pd.Series, catch: pd.Series, vocab: Vocabulary, source: str,
    errors: list[str],
) -> None:
    """Collect rows whose repetitions exceed what their key element allows."""
    bad_reps = []
    for i, (r, element) in enumerate(zip(reps.tolist(), df["element"].tolist(), strict=True)):
        if pd.isna(r) or element not in vocab.elements or catch.iloc[i]:
            continue
        limit = vocab.max_repetitions if element in vocab.repeatable else 1
        if not 1 <= float(r) <= limit:
            bad_reps.append(
                f"line {_line(i)}: repetitions {int(r)} for {element!r} (allowed 1..{limit})"
            )
    if bad_reps:
        errors.append(_rows_message(source, "repetitions out of range", bad_reps))


def _check_duplicates(
    df: pd.DataFrame, key: list[str], source: str, errors: list[str], catch: pd.Series
) -> None:
    """Collect rows answering the same clip twice for one participant (catch trials apart)."""
    # A catch trial may reuse a clip the participant also answered as an ordinary trial.
    dup = pd.Series(False, index=df.index)
    dup[~catch] = df[~catch].duplicated(subset=key, keep=False)
    if dup.any():
        columns = {k: df[k].tolist() for k in key}
        bad = [
            f"line {_line(i)}: " + ", ".join(f"{k}={columns[k][i]}" for k in key)
            for i in _positions(dup)
        ]
        errors.append(_rows_message(source, "duplicate (participant, clip) answers", bad))


def _answer_rows(df: pd.DataFrame, columns: Iterable[str], source: str,
                 what: str) -> tuple[pd.DataFrame, list[str], pd.Series]:
    """Return a renumbered copy of answers, the problems found so far and the catch mask.

    The copy has `columns` and at least one row (else InputError); the problems are rows
    without a participant and bad quality columns, which `_quality_columns` normalises.
    """
    _require_columns(df, columns, source)
    df = df.reset_index(drop=True).copy()
    if df.empty:
        raise InputError(f"{source}: no {what} rows")
    errors: list[str] = []
    _check_participants(df, source, errors)
    return df, errors, _quality_columns(df, source, errors)


def _raise(errors: list[str]) -> None:
    """Raise one InputError with every collected problem."""
    if errors:
        raise InputError("\n".join(errors))


def validate_ratings(
    df: pd.DataFrame, source: str = "ratings", vocabulary: Vocabulary | None = None
) -> pd.DataFrame:
    """Return a clean copy of rating answers, or raise InputError naming the bad rows."""
    vocab = vocabulary or load_vocabulary()
    df, errors, catch = _answer_rows(df, RATING_COLUMNS, source, "rating")
    df["property"] = df["property"].astype(str).str.strip()
    df["element"] = df["element"].astype(str).str.strip()
    # A catch trial's answer is instructed, so the clip it names need not be a rated one.
    _check_names(df, "property", vocab.properties, source, errors, skip=catch)
    _check_names(df, "element", vocab.elements, source, errors, skip=catch)
    ratings = _integer_column(df, "rating", source, errors)
    out_of_range = ratings.notna() & ((ratings < RATING_MIN) | (ratings > RATING_MAX))
    if out_of_range.any():
        raw = df["rating"].tolist()
        bad = [f"line {_line(i)}: rating {raw[i]!r}" for i in _positions(out_of_range)]
        errors.append(_rows_message(source, f"rating outside {RATING_MIN}..{RATING_MAX}", bad))
    reps = _integer_column(df, "repetitions", source, errors, optional=catch)
    _check_repetitions(df, reps, catch, vocab, source, errors)
    df["participant"] = df["participant"].astype(str)
    _check_duplicates(df, ["participant", "property", "element", "repetitions"], source, errors,
                      catch)
    _raise(errors)
    df["rating"] = ratings.astype(int)
    df["repetitions"] = reps.astype(int) if reps.notna().all() else reps.astype("Int64")
    return df


def validate_recognition(
    df: pd.DataFrame, source: str = "recognition", vocabulary: Vocabulary | None = None
) -> pd.DataFrame:
    """Return a clean copy of recognition answers, or raise InputError naming the bad rows."""
    vocab = vocabulary or load_vocabulary()
    df, errors, catch = _answer_rows(df, RECOGNITION_COLUMNS, source, "recognition")
    for column in ("shown_property", "chosen_property"):
        df[column] = df[column].astype(str).str.strip()
        # The property chosen must be one of the answers even on a catch trial; it may
        # name a property group when the study offered groups (offer_groups).
        skip = catch if column == "shown_property" else None
        valid = vocab.properties if column == "shown_property" else (
            *vocab.properties, *vocab.groups)
        _check_names(df, column, valid, source, errors, skip=skip)
    ratio = pd.to_numeric(df["time_ratio"], errors="coerce")
    bad_ratio = (ratio.isna() & ~catch) | (ratio <= 0)
    if bad_ratio.any():
        raw = df["time_ratio"].tolist()
        bad = [f"line {_line(i)}: time_ratio {raw[i]!r}" for i in _positions(bad_ratio)]
        errors.append(_rows_message(source, "time_ratio must be a positive number", bad))
    if "plausible" in df.columns:
        bad_plausible = []
        for i, value in enumerate(df["plausible"].tolist()):
            for name in _split_properties(value):
                if name not in vocab.properties:
                    bad_plausible.append(
                        f"line {_line(i)}: plausible {name!r} is unknown."
                        f"{_suggest(name, vocab.properties)}"
                    )
        if bad_plausible:
            errors.append(_rows_message(source, "unknown plausible property", bad_plausible))
    df["participant"] = df["participant"].astype(str)
    df["time_ratio"] = ratio
    _check_duplicates(df, ["participant", "time_ratio", "shown_property"], source, errors,
                      catch)
    _raise(errors)
    df["correct"] = (df["shown_property"] == df["chosen_property"]).astype(int)
    return df


#: Per-answer columns parsed as numbers where an export has them: (column, whole, low, high).
_QUALITY_NUMBERS: tuple[tuple[str, bool, float, float | None], ...] = (
    ("watched_fraction", False, 0.0, 1.0),
    ("playback_errors", True, 0.0, None),
    ("rt_ms", True, 0.0, None),
)
_TRUE = frozenset({"1", "true", "yes", "t"})
_FALSE = frozenset({"0", "false", "no", "f", "", "nan", "none", "<na>"})


def _quality_columns(df: pd.DataFrame, source: str, errors: list[str]) -> pd.Series:
    """Normalise `simulated`, `catch_expected` and the viewing columns; return the catch mask."""
    if "simulated" in df.columns:
        text = df["simulated"].map(lambda v: "" if pd.isna(v) else str(v).strip().lower())
        bad = ~text.isin(_TRUE | _FALSE)
        if bad.any():
            raw = df["simulated"].tolist()
            errors.append(_rows_message(source, "simulated must be 0 or 1", [
                f"line {_line(i)}: simulated {raw[i]!r}" for i in _positions(bad)]))
        df["simulated"] = text.isin(_TRUE)
    else:
        # An export without the flag marks no bots: every participant counts as a person.
        df["simulated"] = False
    if "catch_expected" in df.columns:
        values = df["catch_expected"].astype("string").str.strip()
        df["catch_expected"] = values.where(values.notna() & values.ne(""), None).astype(object)
    for column, whole, low, high in _QUALITY_NUMBERS:
        if column not in df.columns:
            continue
        numeric = pd.to_numeric(df[column], errors="coerce").astype("float64")
        given = df[column].notna() & df[column].astype(str).str.strip().ne("")
        bad = (given & numeric.isna()) | (numeric < low)
        if high is not None:
            bad |= numeric > high
        if whole:
            bad |= numeric.notna() & (numeric.round() != numeric)
        if bad.any():
            raw = df[column].tolist()
            limits = f"{low:g}..{high:g}" if high is not None else f">= {low:g}"
            kind = "a whole number" if whole else "a number"
            errors.append(_rows_message(source, f"{column} must be {kind} {limits}", [
                f"line {_line(i)}: {column} {raw[i]!r}" for i in _positions(bad)]))
        df[column] = numeric
    return catch_mask(df)


def _split_properties(value: object) -> list[str]:
    """Split a `;`-joined property list, treating empty cells as no properties."""
    if value is None or (isinstance(value, float) and pd.isna(value)):
        return []
    return [p.strip() for p in str(value).split(";") if p.strip()]


def _read_csv(path: Path) -> pd.DataFrame:
    """Read a CSV as strings so validation sees exactly what the file says."""
    try:
        return pd.read_csv(path, dtype=str, keep_default_na=False, na_values=[""])
    except FileNotFoundError as exc:
        raise InputError(f"{path}: no such file") from exc
    except (pd.errors.ParserError, pd.errors.EmptyDataError, UnicodeDecodeError) as exc:
        raise InputError(f"{path}: not a readable CSV ({exc})") from exc


def load_ratings(path: str | Path) -> pd.DataFrame:
    """Load and validate a ratings CSV."""
    path = Path(path)
    return validate_ratings(_read_csv(path), source=str(path))


def load_recognition(path: str | Path) -> pd.DataFrame:
    """Load and validate a recognition CSV."""
    path = Path(path)
    return validate_recognition(_read_csv(path), source=str(path))


@dataclass(frozen=True)
class Answers:
    """Validated answers with the settings of the study they came from."""

    frame: pd.DataFrame
    settings: StudySettings = field(default_factory=StudySettings)
    source: str = ""


def _settings_of(csv_path: Path) -> StudySettings:
    """Return the settings in the study.json beside a CSV, as an InputError if malformed."""
    try:
        return settings_beside(csv_path)
    except PolicyError as exc:
        raise InputError(str(exc)) from exc


def load_rating_answers(path: str | Path) -> Answers:
    """Load a ratings CSV and the study.json beside it (defaults when there is none)."""
    path = Path(path)
    return Answers(load_ratings(path), _settings_of(path), str(path))


def load_recognition_answers(path: str | Path) -> Answers:
    """Load a recognition CSV and the study.json beside it (defaults when there is none)."""
    path = Path(path)
    return Answers(load_recognition(path), _settings_of(path), str(path))


def study_export(database_url: str, slug: str) -> tuple[dict[str, pd.DataFrame], StudySettings]:
    """Return a study's export frames and its settings (the defaults where it records none)."""
    from sqlalchemy.exc import OperationalError, ProgrammingError

    from study.export import export_frames  # type: ignore[import-not-found]
    from study.studies import StudyError

    try:
        exported: dict[Any, Any] = dict(export_frames(database_url, slug))
    except StudyError as exc:
        raise InputError(str(exc)) from exc
    except (OperationalError, ProgrammingError) as exc:
        # A missing table: the database was never upgraded (or is not propcomm's).
        raise InputError(f"{database_url}: no propcomm tables to read study {slug!r} from "
                         "(run `propcomm db upgrade`, or pass --database-url)") from exc
    frames = {str(k): v for k, v in exported.items() if isinstance(v, pd.DataFrame)}
    try:
        settings = study_settings(exported.get("study"), f"study {slug!r}")
    except PolicyError as exc:
        raise InputError(str(exc)) from exc
    return frames, settings


def study_frames(database_url: str, slug: str) -> dict[str, pd.DataFrame]:
    """Return the study's export frames (ratings, recognition, ...) from its database."""
    return study_export(database_url, slug)[0]


def study_answers(database_url: str, slug: str, table: str, what: str, label: str,
                  validate: Callable[..., pd.DataFrame]) -> Answers:
    """Load a study's answer `table` validated, as source "study 'slug' <label>"."""
    frames, settings = study_export(database_url, slug)
    frame = frames.get(table)
    if frame is None or frame.empty:
        raise InputError(f"study {slug!r}: no {what} answers")
    source = f"study {slug!r} {label}"
    return Answers(validate(frame, source=source), settings, source)


def study_rating_answers(database_url: str, slug: str) -> Answers:
    """Load a rating study's answers and settings from its database."""
    return study_answers(database_url, slug, "ratings", "rating", "ratings", validate_ratings)


def study_recognition_answers(database_url: str, slug: str) -> Answers:
    """Load a recognition study's answers and settings from its database."""
    return study_answers(database_url, slug, "recognition", "recognition", "recognition",
                         validate_recognition)


def study_ratings(database_url: str, slug: str) -> pd.DataFrame:
    """Load and validate a rating study's answers from its database."""
    return study_rating_answers(database_url, slug).frame


def study_recognition(database_url: str, slug: str) -> pd.DataFrame:
    """Load and validate a recognition study's answers from its database."""
    return study_recognition_answers(database_url, slug).frame
