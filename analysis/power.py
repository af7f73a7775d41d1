"""Sample sizes before a study, by simulating it from a pilot or from the published tables.

Recognition: participants needed for every recognition rate's participant-clustered 95 %
interval to be no wider than a target, in a share of simulated studies (the assurance).
The interval is the cluster-robust normal one (the ratio estimator's sandwich variance),
which the analysis's participant bootstrap approximates. Simulated participants come
from a pilot (whole pilot participants resampled, so their clustering is kept) or, by
default, from the bots' response model watching the plans of Table II and the shipped
timings, each with their own sharpness (log-normal spread) so that people differ.

Rating: participants needed, in the full design, for the plans to be stable (the chance
that any plan changes below the stopping rule's threshold) in a share of simulated
studies. True utilities come from a pilot's posterior means (Table II elsewhere) or Table
II; rater offsets and noise from the pilot's estimates or the bots' rating model.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import click
import numpy as np
import pandas as pd

from analysis.inputs import (
    Answers,
    InputError,
    load_rating_answers,
    load_recognition_answers,
)
from analysis.quality import ExclusionPolicy, screen
from analysis.simulate import RatingModel
from planner.adaptive import (
    STABLE_BELOW,
    Answer,
    PlanSpace,
    RaterModel,
    fit_posterior,
    plan_space,
    stability_of,
)
from planner.common.method import DEFAULT_RATIOS, PROPERTIES, RATING_MAX, RATING_MIN
from planner.utilities import TABLE2_PATH, load_utilities
from study.trial_types.recognition.bots import RecognitionModel, plan_evidence

KINDS = ("recognition", "rating")
RATES = ("ratio", "property", "overall")
#: The export file each kind's answers are in (study.export writes <kind>.csv).
EXPORT_FILES = {"rating": "ratings.csv", "recognition": "recognition.csv",
                "element-recognition": "element_recognition.csv"}
DEFAULT_SIZES = (5, 10, 15, 20, 30, 40, 60, 80, 100)
#: Spread (sd of the log) of each simulated participant's sharpness under the default prior.
SHARPNESS_SPREAD = 0.4
Z95 = 1.959963984540054


@dataclass(frozen=True)
class PowerRow:
    """One simulated sample size: how often the target was met, and a typical value."""

    participants: int
    assurance: float
    typical: float


@dataclass(frozen=True)
class PowerResult:
    """The sizes simulated, and the smallest one meeting the target with the assurance."""

    kind: str
    rows: tuple[PowerRow, ...]
    needed: int | None
    target: float
    assurance: float
    prior: str
    what: str

    def lines(self) -> list[str]:
        """Return the printed table and verdict."""
        out = [f"prior: {self.prior}", self.what,
               f"{'participants':>12} {'assurance':>10} {'typical':>10}"]
        out += [f"{r.participants:>12d} {r.assurance:>10.1%} {r.typical:>10.3f}"
                for r in self.rows]
        if self.needed is None:
            out.append(f"none of the sizes up to {self.rows[-1].participants} meets the target "
                       f"in {self.assurance:.0%} of simulated studies; try larger "
                       f"--participants")
        else:
            out.append(f"{self.needed} participants meet the target in at least "
                       f"{self.assurance:.0%} of simulated studies")
        return out

    def to_dict(self) -> dict[str, Any]:
        """Return the result as JSON-ready data."""
        return {"kind": self.kind, "target": self.target, "assurance": self.assurance,
                "needed": self.needed, "prior": self.prior, "what": self.what,
                "rows": [r.__dict__ for r in self.rows]}


def read_pilot(path: Path, kind: str) -> Answers:
    """Return a pilot export's answers of `kind`, refusing an export of another kind."""
    path = Path(path)
    wanted = EXPORT_FILES[kind]
    if path.is_dir():
        if not (path / wanted).is_file():
            others = [k for k, f in EXPORT_FILES.items() if (path / f).is_file()]
            found = f"it holds a {others[0]} study's {EXPORT_FILES[others[0]]}" if others \
                else "it holds no answer file"
            raise InputError(f"pilot export {path} is not a {kind} study's: {found}; "
                             f"--kind {kind} needs {wanted}")
        path = path / wanted
    if not path.is_file():
        raise InputError(f"pilot export {path} does not exist")
    try:
        header = pd.read_csv(path, nrows=0).columns
    except (OSError, pd.errors.ParserError, pd.errors.EmptyDataError) as exc:
        raise InputError(f"{path}: not a readable CSV ({exc})") from exc
    marker = {"rating": "rating", "recognition": "chosen_property"}[kind]
    if marker not in header:
        other = next((k for k, m in (("rating", "rating"), ("recognition", "chosen_property"),
                                     ("element-recognition", "chosen")) if m in header), None)
        raise InputError(f"pilot export {path} is not a {kind} study's answers"
                         + (f" (it looks like a {other} export)" if other else "")
                         + f"; --kind {kind} needs a column {marker!r}")
    answers = (load_rating_answers if kind == "rating" else load_recognition_answers)(path)
    column = "rating" if kind == "rating" else "chosen_property"
    kept = screen(answers.frame, answers.settings.policy or ExclusionPolicy(), column).kept
    if kept.empty:
        raise InputError(f"pilot export {path}: no answers left after its exclusion policy")
    return Answers(kept, answers.settings, answers.source)


def clustered_width(correct: np.ndarray[Any, Any], shown: np.ndarray[Any, Any],
                    ) -> np.ndarray[Any, Any]:
    """Return the 95 % cluster-robust interval width of sum(correct)/sum(shown).

    `correct` and `shown` are (studies, participants) counts of one rate.
    """
    total = shown.sum(axis=-1)
    rate = correct.sum(axis=-1) / total
    g = shown.shape[-1]
    spread = ((correct - rate[..., None] * shown) ** 2).sum(axis=-1)
    se = np.sqrt(g / max(g - 1, 1) * spread) / total
    return np.asarray(2 * Z95 * se)


def _smallest(rows: Sequence[PowerRow], assurance: float) -> int | None:
    """Return the smallest size whose assurance reaches `assurance`, if any."""
    return next((r.participants for r in rows if r.assurance >= assurance), None)


def _table2_rows() -> dict[str, dict[str, tuple[float | None, ...]]]:
    """Return Table II as property -> element -> utilities per repetition count."""
    table = load_utilities(TABLE2_PATH)
    return {p: dict(table.elements(p)) for p in table.properties}


def default_recognition_cells(space: PlanSpace | None = None,
                              ) -> tuple[np.ndarray[Any, Any], np.ndarray[Any, Any],
                                         np.ndarray[Any, Any]]:
    """Return per (ratio, property) cell: the plan's evidence per property, shown, ratio index."""
    space = space or plan_space(ratios=DEFAULT_RATIOS)
    rows = _table2_rows()
    plans = space.plans([], np.zeros((1, 0)))
    evidence, shown, ratio = [], [], []
    for j in range(len(space.ratios)):
        for prop in PROPERTIES:
            steps = space.steps(prop, int(plans[prop][0, j]))
            vec = plan_evidence(steps, rows, PROPERTIES)
            evidence.append([vec[p] for p in PROPERTIES])
            shown.append(PROPERTIES.index(prop))
            ratio.append(j)
    return np.array(evidence), np.array(shown), np.array(ratio)


def simulate_default_recognition(n: int, studies: int, rng: np.random.Generator,
                                 cells: tuple[np.ndarray[Any, Any], ...],
                                 model: RecognitionModel | None = None,
                                 ) -> np.ndarray[Any, Any]:
    """Return (studies, n, cells) correct answers of simulated participants, one per cell."""
    model = model or RecognitionModel()
    evidence, shown, _ = cells
    sharpness = model.sharpness * np.exp(rng.normal(0.0, SHARPNESS_SPREAD, (studies, n)))
    logits = sharpness[..., None, None] * evidence[None, None]
    logits -= logits.max(axis=-1, keepdims=True)
    weights = np.exp(logits)
    hit = weights[..., np.arange(len(shown)), shown] / weights.sum(axis=-1)
    return (rng.random(hit.shape) < hit).astype(float)


def pilot_recognition_cells(frame: pd.DataFrame) -> tuple[np.ndarray[Any, Any],
                                                          np.ndarray[Any, Any],
                                                          list[tuple[float, str]]]:
    """Return per pilot participant x (ratio, property) cell: correct and shown counts."""
    data = frame.assign(correct=(frame["chosen_property"] == frame["shown_property"])
                        .astype(float), time_ratio=frame["time_ratio"].astype(float))
    cells = sorted(set(zip(data["time_ratio"], data["shown_property"], strict=True)))
    people = sorted(data["participant"].astype(str).unique())
    cell_of = {c: i for i, c in enumerate(cells)}
    who = {p: i for i, p in enumerate(people)}
    correct = np.zeros((len(people), len(cells)))
    shown = np.zeros_like(correct)
    for p, r, s, c in data[["participant", "time_ratio", "shown_property", "correct"]] \
            .itertuples(index=False):
        i, j = who[str(p)], cell_of[(r, s)]
        correct[i, j] += c
        shown[i, j] += 1
    return correct, shown, cells


def _rate_groups(rate: str, ratios: Any) -> list[np.ndarray[Any, Any]]:
    """Return the cell indices of each rate: per ratio, per cell, or all together."""
    values = np.asarray(ratios)
    if rate == "property":
        return [np.array([i]) for i in range(len(values))]
    if rate == "overall":
        return [np.arange(len(values))]
    return [np.flatnonzero(values == r) for r in np.unique(values)]


def recognition_power(sizes: Sequence[int], target: float, assurance: float, rate: str,
                      studies: int, seed: int, pilot: pd.DataFrame | None = None,
                      ) -> PowerResult:
    """Return, per size, how often the widest clustered 95 % interval is within `target`."""
    _check_power(sizes, target, assurance, studies, width=True)
    if rate not in RATES:
        raise InputError(f"unknown rate {rate!r}; choose one of {list(RATES)}")
    rng = np.random.default_rng(seed)
    if pilot is None:
        cells = default_recognition_cells()
        ratio_of = cells[2]
        prior = ("Table II plans on the shipped timings, answered by the bots' recognition "
                 f"model (sharpness x log-normal spread {SHARPNESS_SPREAD})")
    else:
        p_correct, p_shown, keys = pilot_recognition_cells(pilot)
        ratio_of = np.array([r for r, _ in keys])
        prior = f"{len(p_correct)} pilot participants, resampled whole"
    groups = _rate_groups(rate, ratio_of)
    rows = []
    for n in sizes:
        if pilot is None:
            correct = simulate_default_recognition(n, studies, rng, cells)
            shown = np.ones_like(correct)
        else:
            pick = rng.integers(0, len(p_correct), (studies, n))
            correct, shown = p_correct[pick], p_shown[pick]
        widths = np.stack([clustered_width(correct[..., g].sum(-1), shown[..., g].sum(-1))
                           for g in groups], axis=-1)
        widest = np.nanmax(widths, axis=-1)
        rows.append(PowerRow(int(n), float(np.mean(widest <= target)),
                             float(np.median(widest))))
    what = (f"target: every {rate} recognition rate's clustered 95 % interval at most "
            f"{target:g} wide; typical = median widest interval of {studies} simulated studies")
    return PowerResult("recognition", tuple(rows), _smallest(rows, assurance), target,
                       assurance, prior, what)


def _check_power(sizes: Sequence[int], target: float, assurance: float, studies: int,
                 width: bool) -> None:
    """Raise InputError naming the first power setting out of range."""
    if not sizes or any(int(n) < 2 for n in sizes):
        raise InputError(f"--participants must list sizes of at least 2, got {list(sizes)}")
    if width and not 0 < target <= 1:
        raise InputError(f"--target for recognition is an interval width between 0 and 1, "
                         f"got {target}")
    if not width and not 0 < target < 1:
        raise InputError(f"--target for rating is a probability between 0 and 1, got {target}")
    if not 0 < assurance <= 1:
        raise InputError(f"--assurance must lie in (0, 1], got {assurance}")
    if studies < 2:
        raise InputError(f"--studies must be at least 2, got {studies}")


@dataclass(frozen=True)
class RatingPrior:
    """What simulated rating studies draw from: clips, true utilities, rater deviations."""

    clips: tuple[dict[str, Any], ...]
    truth: np.ndarray[Any, Any]
    offset_sd: float
    noise_sd: float
    space: PlanSpace
    label: str


def default_rating_prior(space: PlanSpace | None = None) -> RatingPrior:
    """Return Table II's rated entries as clips, with the bots' rater offsets and noise."""
    from planner.catalogue import load_catalogue

    defaults = set(load_catalogue().default_sequence)
    clips, truth = [], []
    for prop, row in _table2_rows().items():
        for element, values in row.items():
            for reps, value in enumerate(values, start=1):
                if value is not None and element not in defaults:
                    clips.append({"id": f"{prop}|{element}|{reps}", "kind": "rating",
                                  "property": prop, "element": element, "repetitions": reps})
                    truth.append(float(value))
    model = RatingModel()
    return RatingPrior(tuple(clips), np.array(truth), model.offset_sd, model.noise_sd,
                       space or plan_space(), f"Table II ({len(clips)} clips), rater offset "
                       f"sd {model.offset_sd}, noise sd {model.noise_sd} (the bots' model)")


def pilot_rating_prior(frame: pd.DataFrame) -> RatingPrior:
    """Return the pilot's clips with its posterior means as truth and its estimated deviations."""
    from analysis.stability import StabilityRequest, answer_list, clip_list, study_space

    clips = clip_list(frame)
    post = fit_posterior(clips, answer_list(frame))
    model = post.model if post.estimated else RaterModel()
    how = "estimated from the pilot" if post.estimated else \
        "defaults: the pilot is too small to estimate them"
    return RatingPrior(tuple(clips), post.mean, model.offset_sd, model.noise_sd,
                       study_space(frame, StabilityRequest()),
                       f"{frame['participant'].nunique()} pilot participants' posterior means "
                       f"({len(clips)} clips; Table II elsewhere), rater offset sd "
                       f"{model.offset_sd:.2f}, noise sd {model.noise_sd:.2f} ({how})")


def simulate_full_design(prior: RatingPrior, n: int, rng: np.random.Generator) -> list[Answer]:
    """Return the answers of `n` simulated participants who each rate every clip once."""
    offsets = rng.normal(0.0, prior.offset_sd, n)
    noise = rng.normal(0.0, prior.noise_sd, (n, len(prior.truth)))
    ratings = np.clip(np.rint(prior.truth[None] + offsets[:, None] + noise), RATING_MIN,
                      RATING_MAX)
    ids = [c["id"] for c in prior.clips]
    return [Answer(f"s{i}", ids[j], float(ratings[i, j]))
            for i in range(n) for j in range(len(ids))]


def rating_power(sizes: Sequence[int], target: float, studies: int, seed: int,
                 threshold: float = STABLE_BELOW, tolerance: float = 0.0, draws: int = 300,
                 prior: RatingPrior | None = None) -> PowerResult:
    """Return, per size, how often the full design's plans come out stable."""
    _check_power(sizes, target, target, studies, width=False)
    prior = prior or default_rating_prior()
    keys = [(c["property"], c["element"], c["repetitions"]) for c in prior.clips]
    rng = np.random.default_rng(seed)
    rows = []
    for n in sizes:
        chances = []
        for _ in range(studies):
            post = fit_posterior(prior.clips, simulate_full_design(prior, int(n), rng))
            result = stability_of(prior.space, keys, post.mean,
                                  post.draws(draws, rng), threshold, tolerance=tolerance)
            chances.append(result.any_change)
        rows.append(PowerRow(int(n), float(np.mean(np.array(chances) < threshold)),
                             float(np.median(chances))))
    zone = f", a change counting only beyond {tolerance:g} utility" if tolerance else ""
    what = (f"target: the chance that any plan changes below {threshold:.0%}{zone}, in "
            f"{target:.0%} of {studies} simulated full-design studies; typical = median "
            f"chance that any plan changes")
    return PowerResult("rating", tuple(rows), _smallest(rows, target), target, target,
                       prior.label, what)


def _sizes(text: str) -> tuple[int, ...]:
    """Return the comma-separated participant counts, as a click error if malformed."""
    try:
        sizes = tuple(sorted({int(v) for v in text.split(",") if v.strip()}))
    except ValueError:
        raise click.BadParameter(f"expected whole numbers separated by commas, got {text!r}",
                                 param_hint="--participants") from None
    return sizes


@click.group("design")
def design() -> None:
    """Plan a study before running it."""

@design.command("power")
@click.option("--kind", type=click.Choice(KINDS), required=True)
@click.option("--pilot", type=click.Path(path_type=Path), default=None,
              help="A pilot's export folder (or its answers CSV); default: the "
                   "published Table II and the shipped timings.")
@click.option("--target", type=float, required=True,
              help="recognition: the widest allowed 95 % interval (e.g. 0.2); rating: "
                   "the probability that the plans come out stable (e.g. 0.8).")
@click.option("--participants", "sizes", default=",".join(map(str, DEFAULT_SIZES)),
              show_default=True, help="Sample sizes to simulate.")
@click.option("--rate", type=click.Choice(RATES), default="ratio", show_default=True,
              help="recognition: which rates must meet the width.")
@click.option("--assurance", type=float, default=0.8, show_default=True,
              help="recognition: share of simulated studies that must meet the width.")
@click.option("--threshold", type=float, default=STABLE_BELOW, show_default=True,
              help="rating: the stopping rule's chance that any plan changes.")
@click.option("--tolerance", type=float, default=0.0, show_default=True,
              help="rating: a plan change counts only beyond this much utility.")
@click.option("--studies", type=int, default=None,
              help="Simulated studies per size [default: 200 recognition, 20 rating].")
@click.option("--seed", type=int, default=0, show_default=True)
@click.option("--json", "as_json", is_flag=True, help="Print the result as JSON.")
def power(kind: str, pilot: Path | None, target: float, sizes: str, rate: str,
          assurance: float, threshold: float, tolerance: float, studies: int | None,
          seed: int, as_json: bool) -> None:
    """Simulate studies to find the participants a target needs."""
    import json

    try:
        frame = None if pilot is None else read_pilot(pilot, kind).frame
        if kind == "recognition":
            result = recognition_power(_sizes(sizes), target, assurance, rate,
                                       studies or 200, seed, frame)
        else:
            if not 0 < threshold < 1 or tolerance < 0:
                raise InputError(f"--threshold must lie in (0, 1) and --tolerance be "
                                 f">= 0, got {threshold} and {tolerance}")
            prior = None if frame is None else pilot_rating_prior(frame)
            result = rating_power(_sizes(sizes), target, studies or 20, seed, threshold,
                                  tolerance, prior=prior)
    except (InputError, ValueError) as exc:
        raise click.ClickException(str(exc)) from exc
    if as_json:
        click.echo(json.dumps(result.to_dict(), indent=2))
        return
    for line in result.lines():
        click.echo(line)
