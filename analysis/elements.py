"""Element recognition: what each key element, shown alone in a pick-and-move, makes people think.

The answers come from an `element-recognition` study (one rating clip per trial; the
participant picks one of the eight properties or "none"). The table estimated here is
P(chosen | element, repetitions) with percentile intervals from a bootstrap that
resamples whole participants, since one person's answers are not independent.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from analysis.inputs import (
    Answers,
    InputError,
    Vocabulary,
    _answer_rows,
    _check_duplicates,
    _check_names,
    _check_repetitions,
    _integer_column,
    _raise,
    _read_csv,
    _settings_of,
    catalogue_groups,
    load_vocabulary,
    study_answers,
)
from analysis.quality import drop_catch

#: The answer "none of these" in an element-recognition trial.
NONE = "none"
ELEMENT_COLUMNS: tuple[str, ...] = (
    "participant", "property", "element", "repetitions", "chosen",
)
#: The export file of the element-recognition study kind (docs/formats.md).
EXPORT_NAME = "element_recognition"
TABLE_COLUMNS: list[str] = ["element", "repetitions", "chosen", "n", "count", "rate",
                            "ci_low", "ci_high", "participants"]
N_BOOT = 2000


def element_choices(vocabulary: Vocabulary, groups: Mapping[str, Sequence[str]]) -> tuple[str, ...]:
    """Return every valid answer: the properties, "none" and any group names."""
    return (*vocabulary.properties, NONE, *groups)


def validate_elements(
    df: pd.DataFrame, source: str = "element_recognition",
    vocabulary: Vocabulary | None = None,
    groups: Mapping[str, Sequence[str]] | None = None,
) -> pd.DataFrame:
    """Return a clean copy of element-recognition answers, or raise InputError naming rows."""
    vocab = vocabulary or load_vocabulary()
    groups = catalogue_groups() if groups is None else groups
    df, errors, catch = _answer_rows(df, ELEMENT_COLUMNS, source, "element-recognition")
    for column in ("property", "element", "chosen"):
        df[column] = df[column].astype(str).str.strip()
    _check_names(df, "property", vocab.properties, source, errors, skip=catch)
    _check_names(df, "element", vocab.elements, source, errors, skip=catch)
    _check_names(df, "chosen", element_choices(vocab, groups), source, errors)
    reps = _integer_column(df, "repetitions", source, errors, optional=catch)
    _check_repetitions(df, reps, catch, vocab, source, errors)
    df["participant"] = df["participant"].astype(str)
    # The key compares repetitions as parsed numbers, so "2" and "2.0" are one clip.
    _check_duplicates(df.assign(repetitions=reps), ["participant", "property", "element",
                                                    "repetitions"], source, errors, catch)
    _raise(errors)
    df["repetitions"] = reps.astype(int) if reps.notna().all() else reps.astype("Int64")
    return df


def load_elements(path: str | Path) -> pd.DataFrame:
    """Load and validate an element_recognition.csv."""
    path = Path(path)
    return validate_elements(_read_csv(path), source=str(path))


def load_element_answers(path: str | Path) -> Answers:
    """Load an element_recognition.csv and the study.json beside it."""
    path = Path(path)
    return Answers(load_elements(path), _settings_of(path), str(path))


def study_element_answers(database_url: str, slug: str) -> Answers:
    """Load an element-recognition study's answers and settings from its database."""
    return study_answers(database_url, slug, EXPORT_NAME, "element-recognition",
                         "element recognition", validate_elements)


@dataclass(frozen=True)
class ElementResults:
    """The element-level confusion table and how its intervals were made."""

    table: pd.DataFrame
    choices: tuple[str, ...]
    participants: int
    n_boot: int
    seed: int

    def matrix(self) -> pd.DataFrame:
        """Return rates with one row per (element, repetitions) and one column per answer."""
        wide = self.table.pivot_table(index=["element", "repetitions"], columns="chosen",
                                      values="rate", aggfunc="first", fill_value=0.0)
        return wide.reindex(columns=list(self.choices), fill_value=0.0)

    def note(self) -> str:
        """Return the sentence saying what the intervals are."""
        return (f"rate = share of answers to (element, repetitions) that chose the column; "
                f"95% percentile interval from {self.n_boot} participant-bootstrap resamples "
                f"(seed {self.seed}); {self.participants} participants")


def element_confusion(
    answers: pd.DataFrame, choices: Sequence[str], n_boot: int = N_BOOT, seed: int = 0,
    level: float = 0.95,
) -> ElementResults:
    """Return P(chosen | element, repetitions) with participant-bootstrap intervals."""
    answers = drop_catch(answers)
    if answers.empty:
        raise InputError("no element-recognition answers to analyse (only catch trials)")
    participants = np.sort(answers["participant"].astype(str).unique())
    cells = pd.MultiIndex.from_frame(
        answers[["element", "repetitions"]].astype({"repetitions": int})).unique().sort_values()
    choice_list = list(choices)
    p_idx = np.searchsorted(participants, answers["participant"].astype(str).to_numpy())
    c_idx = cells.get_indexer(pd.MultiIndex.from_frame(
        answers[["element", "repetitions"]].astype({"repetitions": int})))
    k_idx = pd.Index(choice_list).get_indexer(pd.Index(answers["chosen"]))
    counts = np.zeros((len(participants), len(cells), len(choice_list)))
    np.add.at(counts, (p_idx, c_idx, k_idx), 1.0)
    rng = np.random.default_rng(seed)
    n_p = len(participants)
    # A participant drawn k times counts all their answers k times.
    weights = rng.multinomial(n_p, np.full(n_p, 1.0 / n_p), size=n_boot).astype(float)
    boot = np.einsum("bp,pck->bck", weights, counts)
    with np.errstate(invalid="ignore", divide="ignore"):
        boot_rates = boot / boot.sum(axis=2, keepdims=True)
    alpha = (1.0 - level) / 2.0
    low = np.nanquantile(boot_rates, alpha, axis=0)
    high = np.nanquantile(boot_rates, 1.0 - alpha, axis=0)
    totals = counts.sum(axis=0)
    people = (counts.sum(axis=2) > 0).sum(axis=0)
    rows = []
    for c, (element, reps) in enumerate(cells):
        n = float(totals[c].sum())
        for k, chosen in enumerate(choice_list):
            rows.append({"element": element, "repetitions": int(reps), "chosen": chosen,
                         "n": int(n), "count": int(totals[c, k]),
                         "rate": totals[c, k] / n if n else np.nan,
                         "ci_low": float(low[c, k]), "ci_high": float(high[c, k]),
                         "participants": int(people[c])})
    return ElementResults(pd.DataFrame(rows, columns=TABLE_COLUMNS), tuple(choice_list),
                          n_p, n_boot, seed)


def top_answers(results: ElementResults, top: int = 2) -> list[str]:
    """Return one line per (element, repetitions): its most chosen answers and their rates."""
    lines = []
    for (element, reps), group in results.table.groupby(["element", "repetitions"], sort=True):
        best = group.sort_values(["rate", "chosen"], ascending=[False, True]).head(top)
        cells = ", ".join(f"{r.chosen} {r.rate:.0%} ({r.ci_low:.0%}-{r.ci_high:.0%})"
                          for r in best.itertuples(index=False))
        label = f"{element} x{reps}" if int(str(reps)) > 1 else str(element)
        lines.append(f"  {label} (n={int(group['n'].iloc[0])}): {cells}")
    return lines
