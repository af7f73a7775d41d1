"""The study's exclusion policy: which answers and participants the estimates leave out."""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

import pandas as pd

from planner.common.files import FileFormatError, did_you_mean, read_json

#: The kind and schema of the `study.json` a study export writes beside its CSVs.
STUDY_EXPORT_KIND = "propcomm.study-export"
STUDY_EXPORT_SCHEMA = 1
STUDY_FILE = "study.json"


class PolicyError(ValueError):
    """An exclusion policy or study settings file is malformed; the message names the field."""


@dataclass(frozen=True)
class ExclusionPolicy:
    """The rules a study declared; a None (or False) value switches that rule off."""

    min_watched_fraction: float | None = 0.95
    max_playback_errors: int | None = 0
    min_rt_ms: float | None = 200
    catch_trials: bool | None = True
    identical_answers: bool | None = True
    #: False when the analysis runs with --no-exclusions (catch trials still stay out).
    enabled: bool = True
    #: Where the policy came from, for the printed and reported lines.
    source: str = "defaults"

    @classmethod
    def from_mapping(cls, data: Any, source: str) -> ExclusionPolicy:
        """Return the policy a study declared, refusing unknown or mistyped fields."""
        if data is None:
            return cls(source=f"{source} (no policy: defaults)")
        if not isinstance(data, Mapping):
            raise PolicyError(f"{source}: exclusion_policy must be an object, "
                              f"got {type(data).__name__}")
        names = [f.name for f in fields(cls) if f.name not in ("enabled", "source")]
        unknown = [k for k in data if k not in names]
        if unknown:
            raise PolicyError(f"{source}: exclusion_policy has unknown field {unknown[0]!r}."
                              + did_you_mean(str(unknown[0]), names))
        values: dict[str, Any] = {}
        for name in names:
            if name not in data:
                continue
            values[name] = _checked(name, data[name], source)
        return cls(**values, source=source)

    @classmethod
    def off(cls, source: str = "--no-exclusions") -> ExclusionPolicy:
        """Return a policy that excludes nothing (catch trials still never enter estimates)."""
        return cls(None, None, None, None, None, enabled=False, source=source)

    def to_dict(self) -> dict[str, Any]:
        """Return the rules in the study export's JSON form."""
        return {"min_watched_fraction": self.min_watched_fraction,
                "max_playback_errors": self.max_playback_errors,
                "min_rt_ms": self.min_rt_ms, "catch_trials": self.catch_trials,
                "identical_answers": self.identical_answers}

    def describe(self) -> str:
        """Return one line naming every rule and whether it is on."""
        if not self.enabled:
            return f"exclusion policy off ({self.source}): only catch trials are left out"

        def show(value: object) -> str:
            return "off" if value is None or value is False else (
                "on" if value is True else f"{value:g}" if isinstance(value, float) else str(value))

        rules = ", ".join(f"{k} {show(v)}" for k, v in self.to_dict().items())
        return f"exclusion policy ({self.source}): {rules}"


def _checked(name: str, value: Any, source: str) -> Any:
    """Return one policy value after checking its type and range."""
    where = f"{source}: exclusion_policy.{name}"
    if value is None:
        return None
    if name in ("catch_trials", "identical_answers"):
        if not isinstance(value, bool):
            raise PolicyError(f"{where} must be true, false or null, got {value!r}")
        return value
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise PolicyError(f"{where} must be a number or null, got {value!r}")
    if name == "min_watched_fraction" and not 0 <= value <= 1:
        raise PolicyError(f"{where} must lie in 0..1, got {value!r}")
    if value < 0:
        raise PolicyError(f"{where} must not be negative, got {value!r}")
    if name == "max_playback_errors":
        if float(value) != int(value):
            raise PolicyError(f"{where} must be a whole number, got {value!r}")
        return int(value)
    return float(value)


@dataclass(frozen=True)
class StudySettings:
    """What a study export says about the study: its kind and its exclusion policy."""

    policy: ExclusionPolicy = field(default_factory=ExclusionPolicy)
    slug: str | None = None
    study_kind: str | None = None
    viewing_tolerance_s: float | None = None
    catch_trials: int = 0


def study_settings(data: Any, source: str) -> StudySettings:
    """Return the settings of a study export's `study` object (None: the defaults)."""
    if data is None:
        return StudySettings(policy=ExclusionPolicy(source=f"{source}: defaults"))
    if not isinstance(data, Mapping):
        raise PolicyError(f"{source}: study settings must be an object, "
                          f"got {type(data).__name__}")
    catch = data.get("catch_trials", 0)
    if isinstance(catch, bool) or not isinstance(catch, int) or catch < 0:
        raise PolicyError(f"{source}: catch_trials must be a whole number >= 0, got {catch!r}")
    tolerance = data.get("viewing_tolerance_s")
    return StudySettings(
        policy=ExclusionPolicy.from_mapping(data.get("exclusion_policy"), source),
        slug=data.get("slug"), study_kind=data.get("study_kind"),
        viewing_tolerance_s=float(tolerance) if isinstance(tolerance, int | float) else None,
        catch_trials=catch,
    )


def read_study_settings(path: Path | str) -> StudySettings:
    """Read a study export's study.json, checking its kind and schema version."""
    try:
        data = read_json(path, STUDY_EXPORT_KIND, STUDY_EXPORT_SCHEMA)
    except FileFormatError as exc:
        raise PolicyError(str(exc)) from exc
    return study_settings(data, str(path))


def settings_beside(csv_path: Path | str) -> StudySettings:
    """Return the settings in the study.json beside an exported CSV, else the defaults."""
    path = Path(csv_path).parent / STUDY_FILE
    if path.is_file():
        return read_study_settings(path)
    return StudySettings(policy=ExclusionPolicy(source=f"defaults: no {STUDY_FILE} beside "
                                                       f"{Path(csv_path).name}"))


def catch_mask(answers: pd.DataFrame) -> pd.Series:
    """Return which answers are catch (instructed-response) trials."""
    if "catch_expected" not in answers.columns:
        return pd.Series(False, index=answers.index)
    values = answers["catch_expected"]
    return values.notna() & values.astype(str).str.strip().ne("")


def drop_catch(answers: pd.DataFrame) -> pd.DataFrame:
    """Return the answers without catch trials, which never enter an estimate."""
    mask = catch_mask(answers)
    return answers if not mask.any() else answers[~mask].reset_index(drop=True)


@dataclass(frozen=True)
class RuleCount:
    """What one rule excluded beyond the rules applied before it."""

    rule: str
    description: str
    participants: int
    answers: int
    applied: bool
    note: str = ""

    def line(self) -> str:
        """Return the printed line for this rule."""
        if not self.applied:
            return f"  {self.description}: not applied ({self.note})"
        who = (f"{self.participants} participant{'s' if self.participants != 1 else ''} "
               f"({self.answers} answers)" if self.rule.startswith("participant")
               else f"{self.answers} answer{'s' if self.answers != 1 else ''}")
        return f"  {self.description}: {who}" + (f"; {self.note}" if self.note else "")


@dataclass(frozen=True)
class Screening:
    """Answers after the policy: what is kept, the catch trials, and what each rule did."""

    kept: pd.DataFrame
    catch: pd.DataFrame
    rules: tuple[RuleCount, ...]
    excluded: Mapping[str, tuple[str, ...]]
    policy: ExclusionPolicy
    answers_total: int
    participants_total: int

    @property
    def participants_kept(self) -> int:
        """Return how many participants have at least one answer kept."""
        return int(self.kept["participant"].nunique())

    @property
    def simulated_participants(self) -> int:
        """Return how many participants whose answers were kept are simulated."""
        return simulated_participants(self.kept)

    def lines(self) -> list[str]:
        """Return the printed summary: the policy, each rule's count and what is kept."""
        out = [self.policy.describe()]
        if len(self.catch):
            out.append(f"  catch trials left out of every estimate: {len(self.catch)} answers")
        out += [r.line() for r in self.rules if r.applied or self.policy.enabled]
        out.append(f"  kept: {self.participants_kept} of {self.participants_total} "
                   f"participants, {len(self.kept)} of {self.answers_total} answers")
        return out

    def to_dict(self) -> dict[str, Any]:
        """Return the screening as JSON-ready data (exclusions.json)."""
        return {
            "policy": self.policy.to_dict(), "enabled": self.policy.enabled,
            "source": self.policy.source,
            "order": "rules applied in this order; each count is what the rule excluded "
                     "beyond the rules before it",
            "catch_answers": len(self.catch),
            "rules": [asdict(r) for r in self.rules],
            "answers_total": self.answers_total, "answers_kept": len(self.kept),
            "participants_total": self.participants_total,
            "participants_kept": self.participants_kept,
            "excluded_participants": {p: list(r) for p, r in sorted(self.excluded.items())},
            "simulated_participants": self.simulated_participants,
        }


def simulated_participants(answers: pd.DataFrame) -> int:
    """Return how many distinct participants in the answers are flagged simulated."""
    if "simulated" not in answers.columns or answers.empty:
        return 0
    flagged = answers.loc[answers["simulated"].astype(bool), "participant"]
    return int(flagged.nunique())


def _failed_catch(catch: pd.DataFrame, answer_column: str) -> set[str]:
    """Return participants who gave another answer than a catch trial instructed."""
    failed: set[str] = set()
    for pid, expected, given in zip(catch["participant"], catch["catch_expected"],
                                    catch[answer_column], strict=True):
        if not _matches(str(expected).strip(), given, answer_column):
            failed.add(str(pid))
    return failed


def _matches(expected: str, given: object, answer_column: str) -> bool:
    """Return whether an answer is the one a catch trial instructed."""
    if given is None or (isinstance(given, float) and math.isnan(given)):
        return False
    if answer_column == "rating":
        try:
            return int(float(expected)) == int(float(str(given)))
        except ValueError:
            return False
    return str(given).strip() == expected


def _identical(answers: pd.DataFrame, answer_column: str) -> set[str]:
    """Return participants who gave one and the same answer to every trial (two or more)."""
    grouped = answers.groupby("participant")[answer_column].agg(["count", "nunique"])
    return {str(p) for p in grouped.index[(grouped["count"] >= 2) & (grouped["nunique"] == 1)]}


#: Answer rules: (rule name, column, policy field, which side of the limit is excluded).
_ANSWER_RULES: tuple[tuple[str, str, str, str], ...] = (
    ("answer: watched_fraction", "watched_fraction", "min_watched_fraction", "<"),
    ("answer: playback_errors", "playback_errors", "max_playback_errors", ">"),
    ("answer: rt_ms", "rt_ms", "min_rt_ms", "<"),
)


def screen(answers: pd.DataFrame, policy: ExclusionPolicy, answer_column: str) -> Screening:
    """Apply the policy: participant rules first, then answer rules; catch trials apart."""
    is_catch = catch_mask(answers)
    catch = answers[is_catch].reset_index(drop=True)
    trials = answers[~is_catch].reset_index(drop=True)
    participants_total = int(answers["participant"].nunique())
    excluded: dict[str, list[str]] = {}
    rules: list[RuleCount] = []
    remaining = trials

    def drop_people(rule: str, description: str, people: set[str], on: bool,
                    note: str = "") -> None:
        nonlocal remaining
        if not on:
            rules.append(RuleCount(rule, description, 0, 0, False, note or "switched off"))
            return
        new = {p for p in people if p in set(remaining["participant"])}
        for pid in sorted(people):
            excluded.setdefault(pid, []).append(description)
        mask = remaining["participant"].isin(new)
        rules.append(RuleCount(rule, description, len(new), int(mask.sum()), True, note))
        remaining = remaining[~mask]

    catch_on = bool(policy.catch_trials)
    if catch_on and "catch_expected" not in answers.columns:
        drop_people("participant: catch trials", "failed a catch trial", set(), False,
                    "the export has no catch_expected column")
    else:
        failed = _failed_catch(catch, answer_column) if catch_on else set()
        drop_people("participant: catch trials", "failed a catch trial", failed, catch_on,
                    "" if len(catch) or not catch_on else "the study had no catch trials")
    drop_people("participant: identical answers", "gave the same answer to every trial",
                _identical(trials, answer_column) if policy.identical_answers else set(),
                bool(policy.identical_answers))

    for rule, column, name, sign in _ANSWER_RULES:
        limit = getattr(policy, name)
        description = f"{column} {sign} {limit:g}" if limit is not None else column
        if limit is None:
            rules.append(RuleCount(rule, description, 0, 0, False, "switched off"))
            continue
        if column not in remaining.columns:
            rules.append(RuleCount(rule, description, 0, 0, False,
                                   f"the answers have no {column} column"))
            continue
        values = pd.to_numeric(remaining[column], errors="coerce").astype("float64")
        bad = values < limit if sign == "<" else values > limit
        unknown = int(values.isna().sum())
        note = f"{unknown} answers without a value kept" if unknown else ""
        rules.append(RuleCount(rule, description, 0, int(bad.sum()), True, note))
        remaining = remaining[~bad.to_numpy()]

    return Screening(
        kept=remaining.reset_index(drop=True), catch=catch, rules=tuple(rules),
        excluded={p: tuple(r) for p, r in excluded.items()}, policy=policy,
        answers_total=len(trials), participants_total=participants_total,
    )
