"""Posterior utilities with rater offsets, plan stability, and the clips to rate next.

The model is the analysis's mixed model in Bayesian form: a rating is the clip's utility
plus the rater's offset plus noise, offsets ~ N(0, offset_sd^2), noise ~ N(0, noise_sd^2),
and each utility has a weak N(prior_mean, prior_sd^2) prior. Given the two standard
deviations the posterior of the utilities is Gaussian and exact (the offsets are
integrated out), so draws from it are cheap; the deviations are moment estimates from the
answers once there are enough of them, else the defaults.

A plan is stable when more participants are unlikely to change it: its change probability
is the posterior probability that the plan under the true utilities differs from the plan
under the posterior mean. The clips a new participant rates are those whose ratings are
expected to lower the summed change probability the most (value of information, greedy),
counting answers still in flight as if given, so concurrent arrivals get different clips.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from functools import lru_cache
from typing import Any

import numpy as np
from scipy import linalg, special

from planner.common.method import DEFAULT_RATIOS, RATING_MAX, RATING_MIN
from planner.generator.draws import SequenceSet, enumerate_sequences

ClipKey = tuple[str, str, int]
#: Below this study-wide chance that any plan changes, the plans count as stable.
STABLE_BELOW = 0.05
#: The fewest clips a participant can get and still have their positions counterbalanced.
MIN_CLIPS = 2
#: Rival plans kept per property x ratio when valuing ratings (the most frequent ones).
MAX_RIVALS = 8
#: Gauss-Hermite nodes for the expectation over what a new rating would say.
_NODES, _WEIGHTS = np.polynomial.hermite_e.hermegauss(12)
_WEIGHTS = _WEIGHTS / math.sqrt(2.0 * math.pi)
#: Degrees of freedom the moment estimates of the deviations need before they replace the defaults.
MIN_DF = 30


@dataclass(frozen=True)
class Answer:
    """One rating of one clip; `rating` None means the trial is leased but not answered."""

    participant: str
    clip: str
    rating: float | None = None


@dataclass(frozen=True)
class RaterModel:
    """The deviations and prior of the rating model."""

    noise_sd: float = 0.8
    offset_sd: float = 0.5
    prior_mean: float = 0.0
    prior_sd: float = 2.0

    def __post_init__(self) -> None:
        for name in ("noise_sd", "offset_sd", "prior_sd"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a positive number, got {value!r}")


@dataclass(frozen=True)
class PlanSpace:
    """Every property's executable sequences up to the longest ratio, and the base table."""

    ratios: tuple[float, ...]
    limits_s: tuple[float, ...]
    sets: Mapping[str, SequenceSet]
    #: Per property, the base table's utility of each column (used where no clip rates it).
    base: Mapping[str, np.ndarray[Any, Any]]
    transitions: str = "measured"

    @property
    def properties(self) -> tuple[str, ...]:
        """Return the properties planned, in table order."""
        return tuple(self.sets)

    def locate(self, key: ClipKey) -> tuple[str, int]:
        """Return the property and column a clip's (property, element, repetitions) sets."""
        prop, element, reps = key
        if prop not in self.sets:
            raise ValueError(f"clip property {prop!r} is not planned; planned properties: "
                             f"{list(self.sets)}")
        col = self.sets[prop].column_index().get((element, int(reps)))
        if col is None:
            raise ValueError(f"clip ({prop}, {element}, x{reps}) is not an option the planner "
                             f"offers for {prop}")
        return prop, col

    def tables(self, keys: Sequence[ClipKey],
               values: np.ndarray[Any, Any]) -> dict[str, np.ndarray[Any, Any]]:
        """Return per property the column utilities under each row of clip `values`."""
        values = np.atleast_2d(values)
        where: dict[str, tuple[list[int], list[int]]] = {p: ([], []) for p in self.sets}
        for i, key in enumerate(keys):
            prop, col = self.locate(key)
            where[prop][0].append(i)
            where[prop][1].append(col)
        out = {}
        for prop in self.sets:
            table = np.tile(self.base[prop], (len(values), 1))
            clips, cols = where[prop]
            table[:, cols] = values[:, clips]
            out[prop] = table
        return out

    def plans(self, keys: Sequence[ClipKey],
              values: np.ndarray[Any, Any]) -> dict[str, np.ndarray[Any, Any]]:
        """Return per property the best row at each ratio under each row of clip `values`."""
        return {prop: self.sets[prop].best(table, self.limits_s)
                for prop, table in self.tables(keys, values).items()}

    def steps(self, prop: str, row: int) -> tuple[tuple[str, int], ...]:
        """Return the sequence of one row (empty when nothing fits)."""
        return () if row < 0 else self.sets[prop].steps[row]


def plan_space(catalogue: Any = None, timings: Any = None, utilities: Any = None,
               transitions: str = "measured",
               ratios: Sequence[float] = DEFAULT_RATIOS) -> PlanSpace:
    """Return the plan space of a catalogue, timings and base table (shipped ones by default)."""
    from planner.catalogue import load_catalogue
    from planner.generator import build_problem
    from planner.timings import load_timings
    from planner.utilities import TABLE2_PATH, load_utilities

    ratios = tuple(float(r) for r in ratios)
    if not ratios or any(not math.isfinite(r) or r < 1 for r in ratios):
        raise ValueError(f"time ratios must be numbers >= 1, got {list(ratios)}")
    catalogue = catalogue or load_catalogue()
    timings = timings or load_timings()
    utilities = utilities or load_utilities(TABLE2_PATH, catalogue)
    default_s = timings.default_duration(catalogue.default_sequence)
    limits = tuple(r * default_s for r in ratios)
    sets, base = {}, {}
    for prop in utilities.properties:
        problem = build_problem(prop, catalogue, timings, utilities, transitions)
        sets[prop] = enumerate_sequences(problem, max(limits))
        base[prop] = sets[prop].point(utilities.elements(prop))
    return PlanSpace(ratios, limits, sets, base, transitions)


@lru_cache(maxsize=4)
def default_space(transitions: str = "measured",
                  ratios: tuple[float, ...] = DEFAULT_RATIOS) -> PlanSpace:
    """Return (cached) the plan space of the shipped catalogue, timings and Table II."""
    return plan_space(transitions=transitions, ratios=ratios)


def clip_keys(clips: Sequence[Mapping[str, Any]]) -> tuple[tuple[str, ...], tuple[ClipKey, ...]]:
    """Return the ids and (property, element, repetitions) of rating clips, checked."""
    if not clips:
        raise ValueError("the study has no clips to allocate")
    ids: list[str] = []
    keys: list[ClipKey] = []
    for clip in clips:
        kind = clip.get("kind", "rating")
        if kind != "rating":
            raise ValueError(f"adaptive allocation needs rating clips; clip {clip.get('id')!r} "
                             f"is a {kind} clip")
        missing = [k for k in ("id", "property", "element", "repetitions") if clip.get(k) is None]
        if missing:
            raise ValueError(f"clip {clip.get('id')!r} lacks {', '.join(missing)}")
        ids.append(str(clip["id"]))
        keys.append((str(clip["property"]), str(clip["element"]), int(clip["repetitions"])))
    seen = set()
    for i in ids:
        if i in seen:
            raise ValueError(f"clip id {i!r} appears twice in the clip list")
        seen.add(i)
    return tuple(ids), tuple(keys)


def resolve_k(n_clips: int, k: int | None, min_clips: int = MIN_CLIPS) -> int:
    """Return the clips per participant (default: a third of the clips), checked."""
    if n_clips < min_clips:
        raise ValueError(f"an adaptive study needs at least {min_clips} clips to counterbalance; "
                         f"this clip set has {n_clips}")
    if k is None:
        return max(min_clips, min(n_clips, round(n_clips / 3)))
    if isinstance(k, bool) or not isinstance(k, int | np.integer):
        raise ValueError(f"clips per participant must be a whole number, got {k!r}")
    if k > n_clips:
        raise ValueError(f"clips per participant {k} is more than the study's {n_clips} clips")
    if k < min_clips:
        raise ValueError(f"clips per participant {k} is below the {min_clips} that "
                         f"counterbalancing positions needs")
    return int(k)


def check_adaptive(kind: str, clips: Sequence[Mapping[str, Any]], k: int | None,
                   min_clips: int = MIN_CLIPS, space: PlanSpace | None = None) -> int:
    """Return K for an adaptive study of `kind` over `clips`, or raise naming what is wrong."""
    if kind != "rating":
        raise ValueError(f"--adaptive applies to rating studies only, not a {kind} study")
    _, keys = clip_keys(clips)
    space = space or default_space()
    for key in keys:
        space.locate(key)
    return resolve_k(len(keys), k, min_clips)


@dataclass(frozen=True)
class Posterior:
    """The utilities' Gaussian posterior given the answers, and once those in flight arrive."""

    ids: tuple[str, ...]
    keys: tuple[ClipKey, ...]
    mean: np.ndarray[Any, Any]
    cov: np.ndarray[Any, Any]
    cov_after: np.ndarray[Any, Any]
    model: RaterModel
    #: Ratings per clip, answered and in flight.
    answered: np.ndarray[Any, Any]
    pending: np.ndarray[Any, Any]
    participants: int = 0
    estimated: bool = field(default=False)

    def draws(self, n: int, seed: int | np.random.Generator = 0,
              after: bool = False) -> np.ndarray[Any, Any]:
        """Return `n` draws of the utilities (from cov_after with `after`)."""
        rng = np.random.default_rng(seed)
        cov = self.cov_after if after else self.cov
        root = _root(cov)
        return self.mean + rng.standard_normal((n, len(self.mean))) @ root.T


def _root(cov: np.ndarray[Any, Any]) -> np.ndarray[Any, Any]:
    """Return a lower-triangular L with L L^T = cov (a little jitter if it is near singular)."""
    jitter = 0.0
    for _ in range(6):
        try:
            return np.linalg.cholesky(cov + jitter * np.eye(len(cov)))
        except np.linalg.LinAlgError:
            jitter = max(jitter * 10, 1e-10)
    raise ValueError("the posterior covariance is not positive definite")


def _answers(ids: Sequence[str], answers: Sequence[Answer | tuple[Any, ...]],
             ) -> tuple[np.ndarray[Any, Any], np.ndarray[Any, Any], np.ndarray[Any, Any], int]:
    """Return participant index, clip index and rating (NaN in flight) of every answer."""
    where = {c: i for i, c in enumerate(ids)}
    people: dict[str, int] = {}
    p_idx, c_idx, y = [], [], []
    for a in answers:
        a = a if isinstance(a, Answer) else Answer(*a)
        if a.clip not in where:
            raise ValueError(f"an answer of participant {a.participant!r} names clip "
                             f"{a.clip!r}, which is not in the study's clip list")
        rating = math.nan if a.rating is None else float(a.rating)
        if a.rating is not None and not RATING_MIN <= rating <= RATING_MAX:
            raise ValueError(f"rating {a.rating!r} of clip {a.clip!r} is outside "
                             f"{RATING_MIN}..{RATING_MAX}")
        p_idx.append(people.setdefault(str(a.participant), len(people)))
        c_idx.append(where[a.clip])
        y.append(rating)
    return (np.array(p_idx, dtype=np.intp), np.array(c_idx, dtype=np.intp),
            np.array(y, dtype=float), len(people))


def _two_way(p: np.ndarray[Any, Any], c: np.ndarray[Any, Any], y: np.ndarray[Any, Any],
             sweeps: int = 200) -> tuple[np.ndarray[Any, Any], np.ndarray[Any, Any]]:
    """Return least-squares clip and rater effects (rater effects centred) by backfitting."""
    per_clip = np.bincount(c).astype(float)
    per_rater = np.bincount(p).astype(float)
    raters = np.zeros(len(per_rater))
    clips = np.zeros(len(per_clip))
    for _ in range(sweeps):
        clips = np.bincount(c, y - raters[p]) / per_clip
        new = np.bincount(p, y - clips[c]) / per_rater
        new -= new.mean()
        done = np.max(np.abs(new - raters)) < 1e-10
        raters = new
        if done:
            break
    return np.bincount(c, y - raters[p]) / per_clip, raters


def estimate_rater_model(p: np.ndarray[Any, Any], c: np.ndarray[Any, Any],
                         y: np.ndarray[Any, Any], fallback: RaterModel = RaterModel(),
                         ) -> tuple[RaterModel, bool]:
    """Return moment estimates of the deviations (and True), or `fallback` (and False).

    The noise variance is the residual variance of the fit with fixed clip and rater
    effects; the offset variance is the spread of the rater effects minus the part their
    own estimation error explains.
    """
    _, p = np.unique(p, return_inverse=True)
    _, c = np.unique(c, return_inverse=True)
    n, people, clips = len(y), int(p.max(initial=-1)) + 1, int(c.max(initial=-1)) + 1
    df = n - people - clips + 1
    if people < 3 or df < MIN_DF:
        return fallback, False
    clip_effect, offsets = _two_way(p, c, y)
    residual = y - clip_effect[c] - offsets[p]
    noise = float(residual @ residual) / df
    spread = float(np.var(offsets, ddof=1)) - noise * float(np.mean(1 / np.bincount(p)))
    noise_sd = max(math.sqrt(noise), 0.05)
    offset_sd = max(math.sqrt(max(spread, 0.0)), 0.05)
    return RaterModel(noise_sd, offset_sd, fallback.prior_mean, fallback.prior_sd), True


def _gaussian(p: np.ndarray[Any, Any], c: np.ndarray[Any, Any], y: np.ndarray[Any, Any] | None,
              n_clips: int, n_people: int, model: RaterModel,
              ) -> tuple[np.ndarray[Any, Any], np.ndarray[Any, Any]]:
    """Return the utilities' posterior mean (prior mean if `y` is None) and covariance."""
    size = n_clips + n_people
    precision = np.zeros((size, size))
    diag = np.r_[np.full(n_clips, model.prior_sd ** -2), np.full(n_people, model.offset_sd ** -2)]
    precision[np.diag_indices(size)] = diag
    w = model.noise_sd ** -2
    q = n_clips + p
    np.add.at(precision, (c, c), w)
    np.add.at(precision, (q, q), w)
    np.add.at(precision, (c, q), w)
    np.add.at(precision, (q, c), w)
    factor = linalg.cho_factor(precision, lower=True)
    cov = linalg.cho_solve(factor, np.eye(size))[:n_clips, :n_clips]
    rhs = np.zeros(size)
    rhs[:n_clips] = model.prior_mean * model.prior_sd ** -2
    if y is not None:
        np.add.at(rhs, c, w * y)
        np.add.at(rhs, q, w * y)
    mean = linalg.cho_solve(factor, rhs)[:n_clips]
    return mean, (cov + cov.T) / 2


def fit_posterior(clips: Sequence[Mapping[str, Any]],
                  answers: Sequence[Answer | tuple[Any, ...]],
                  model: RaterModel | None = None) -> Posterior:
    """Return the posterior of every clip's utility given the answers (in flight: rating None)."""
    ids, keys = clip_keys(clips)
    p, c, y, people = _answers(ids, answers)
    done = ~np.isnan(y)
    estimated = False
    if model is None:
        model, estimated = estimate_rater_model(p[done], c[done], y[done])
    mean, cov = _gaussian(p[done], c[done], y[done], len(ids), people, model)
    _, cov_after = _gaussian(p, c, None, len(ids), people, model)
    return Posterior(ids, keys, mean, cov, cov_after, model,
                     np.bincount(c[done], minlength=len(ids)),
                     np.bincount(c[~done], minlength=len(ids)), people, estimated)


@dataclass(frozen=True)
class PlanStability:
    """Per property x ratio, the chance the plan changes; and the chance any plan does."""

    properties: tuple[str, ...]
    ratios: tuple[float, ...]
    #: change[i, j]: property i, ratio j.
    change: np.ndarray[Any, Any]
    any_change: float
    plans: Mapping[tuple[str, float], tuple[tuple[str, int], ...]]
    draws: int
    threshold: float = STABLE_BELOW
    method: str = "posterior"
    tolerance: float = 0.0

    @property
    def stable(self) -> bool:
        """Return whether the study-wide chance that any plan changes is below the threshold."""
        return self.any_change < self.threshold

    def rows(self) -> list[dict[str, Any]]:
        """Return one JSON-ready row per property x ratio."""
        return [{"property": prop, "time_ratio": ratio,
                 "change_probability": float(self.change[i, j]),
                 "plan": " + ".join(f"{e} x{r}" if r > 1 else e
                                    for e, r in self.plans[(prop, ratio)])}
                for i, prop in enumerate(self.properties)
                for j, ratio in enumerate(self.ratios)]

    def summary(self) -> str:
        """Return one line saying whether the plans are stable."""
        verdict = "stable: recruiting more participants is unlikely to change a plan" \
            if self.stable else "not stable yet"
        return (f"chance that any of the {self.change.size} plans changes: "
                f"{self.any_change:.1%} ({self.method}, {self.draws} draws); "
                f"threshold {self.threshold:.0%}: {verdict}")


def stability_of(space: PlanSpace, keys: Sequence[ClipKey], estimate: np.ndarray[Any, Any],
                 samples: np.ndarray[Any, Any], threshold: float = STABLE_BELOW,
                 method: str = "posterior", tolerance: float = 0.0) -> PlanStability:
    """Return how often plans under `samples` differ from the plans under `estimate`.

    With a `tolerance`, a sample counts as changing a plan only if its own best plan beats
    the estimate's plan by more than that much utility under the sample (an indifference
    zone: two plans within it are equally good answers).
    """
    if not 0 < threshold < 1:
        raise ValueError(f"the stability threshold must lie between 0 and 1, got {threshold!r}")
    if not (math.isfinite(tolerance) and tolerance >= 0):
        raise ValueError(f"the tolerance must be a utility >= 0, got {tolerance!r}")
    reference = space.plans(keys, estimate)
    tables = space.tables(keys, samples)
    change = np.zeros((len(space.properties), len(space.ratios)))
    differs = np.zeros(len(samples), dtype=bool)
    plans = {}
    for i, prop in enumerate(space.properties):
        ss, table = space.sets[prop], tables[prop]
        best = ss.best(table, space.limits_s)
        moved = best != reference[prop][0]
        if tolerance > 0:
            for j in range(len(space.ratios)):
                gap = ss.incidence[best[:, j]] - ss.incidence[reference[prop][0, j]]
                moved[:, j] &= (gap * table).sum(axis=1) > tolerance
        change[i] = moved.mean(axis=0)
        differs |= moved.any(axis=1)
        for j, ratio in enumerate(space.ratios):
            plans[(prop, ratio)] = space.steps(prop, int(reference[prop][0, j]))
    return PlanStability(space.properties, space.ratios, change, float(differs.mean()), plans,
                         len(samples), threshold, method, tolerance)


def plan_stability(clips: Sequence[Mapping[str, Any]],
                   answers: Sequence[Answer | tuple[Any, ...]], *,
                   space: PlanSpace | None = None, model: RaterModel | None = None,
                   draws: int = 1000, seed: int = 0, threshold: float = STABLE_BELOW,
                   tolerance: float = 0.0) -> PlanStability:
    """Return the posterior chance that each plan, and any plan, changes with more raters."""
    if draws < 1:
        raise ValueError(f"draws must be at least 1, got {draws}")
    space = space or default_space()
    post = fit_posterior(clips, answers, model)
    return stability_of(space, post.keys, post.mean, post.draws(draws, seed), threshold,
                        tolerance=tolerance)


def _rivals(space: PlanSpace, post: Posterior, draws: int,
            seed: int) -> tuple[np.ndarray[Any, Any], np.ndarray[Any, Any]]:
    """Return contrasts (plan minus rival, on the clips) and their posterior mean margins.

    The rivals of a plan are the other plans that win under some posterior draw; only
    contrasts some clip's rating can move are kept.
    """
    reference = space.plans(post.keys, post.mean)
    drawn = space.plans(post.keys, post.draws(draws, seed, after=True))
    clip_of: dict[str, tuple[list[int], list[int]]] = {p: ([], []) for p in space.sets}
    for i, key in enumerate(post.keys):
        prop, col = space.locate(key)
        clip_of[prop][0].append(i)
        clip_of[prop][1].append(col)
    contrasts, margins = [], []
    for prop, ss in space.sets.items():
        clips, cols = clip_of[prop]
        if not clips:
            continue
        utility = space.base[prop].copy()
        utility[cols] = post.mean[clips]
        for j in range(len(space.ratios)):
            ref = int(reference[prop][0, j])
            rows, counts = np.unique(drawn[prop][:, j], return_counts=True)
            order = np.argsort(-counts, kind="stable")
            for rival in [int(r) for r in rows[order] if r != ref and r >= 0][:MAX_RIVALS]:
                w = ss.incidence[ref] - ss.incidence[rival]
                on_clips = np.zeros(len(post.keys))
                on_clips[clips] = w[cols]
                if np.any(on_clips):
                    contrasts.append(on_clips)
                    margins.append(float(w @ utility))
    if not contrasts:
        return np.zeros((0, len(post.keys))), np.zeros(0)
    return np.array(contrasts), np.array(margins)


def _wrong_after(margin: np.ndarray[Any, Any], var: np.ndarray[Any, Any],
                 shift: np.ndarray[Any, Any]) -> np.ndarray[Any, Any]:
    """Return E[P(wrong plan)] once a rating moves the margin by N(0, shift) and var falls."""
    left = np.sqrt(np.maximum(var[:, None] - shift, 1e-12))
    spread = np.sqrt(np.maximum(shift, 0.0))
    total = np.zeros_like(left)
    for z, weight in zip(_NODES, _WEIGHTS, strict=True):
        total += weight * special.ndtr(-np.abs(margin[:, None] + spread * z) / left)
    return total


class _Allocation:
    """The joint covariance of the utilities and the new rater's offset, and the contrasts.

    `reach` = contrasts @ joint is kept up to date by rank-one updates, so valuing every
    clip after each pick costs (contrasts x clips), not (contrasts x clips^2).
    """

    def __init__(self, cov: np.ndarray[Any, Any], offset_var: float, noise_var: float,
                 contrasts: np.ndarray[Any, Any], margins: np.ndarray[Any, Any]) -> None:
        n = len(cov)
        self.n, self.noise_var = n, noise_var
        self.joint = np.zeros((n + 1, n + 1))
        self.joint[:n, :n] = cov
        self.joint[n, n] = offset_var
        self.contrasts = np.c_[contrasts, np.zeros(len(contrasts))]
        self.margins = margins
        self.reach = self.contrasts @ self.joint

    def gains(self) -> np.ndarray[Any, Any]:
        """Return, per clip, how much one rating by the new rater lowers the summed P(wrong)."""
        n, joint = self.n, self.joint
        var = np.maximum((self.reach * self.contrasts).sum(axis=1), 1e-12)
        before = special.ndtr(-np.abs(self.margins) / np.sqrt(var))
        # P(wrong) can only fall (it is a concave function of a martingale), so pairs
        # already nearly certain cannot gain and are left out.
        live = before > 1e-7
        out = np.zeros(n)
        if not live.any():
            return out
        # Rating clip i by the new rater observes utility i plus that rater's offset.
        toward = self.reach[live, :n] + self.reach[live, n][:, None]
        denom = np.diag(joint)[:n] + 2 * joint[:n, n] + joint[n, n] + self.noise_var
        shift = toward ** 2 / denom[None, :]
        moved = shift.max(axis=0) > 0
        after = _wrong_after(self.margins[live], var[live], shift[:, moved])
        out[moved] = (before[live][:, None] - after).sum(axis=0)
        return out

    def observe(self, i: int) -> None:
        """Update the joint covariance once the new rater's rating of clip i is known."""
        n, joint = self.n, self.joint
        h = joint[:, i] + joint[:, n]
        denom = joint[i, i] + 2 * joint[i, n] + joint[n, n] + self.noise_var
        self.joint = joint - np.outer(h, h) / denom
        self.reach -= np.outer(self.contrasts @ h, h) / denom


def next_clips(clips: Sequence[Mapping[str, Any]],
               answers: Sequence[Answer | tuple[Any, ...]], k: int | None = None, *,
               space: PlanSpace | None = None, model: RaterModel | None = None,
               draws: int = 400, seed: int = 0, min_clips: int = MIN_CLIPS) -> list[str]:
    """Return the ids of the K clips the next participant should rate, most valuable first.

    `answers` holds every answer so far of the participants the study keeps, with rating
    None for trials leased but not yet answered. Where no rating can change a plan any
    more, the clips with the fewest ratings come next.
    """
    ids, _ = clip_keys(clips)
    k = resolve_k(len(ids), k, min_clips)
    space = space or default_space()
    post = fit_posterior(clips, answers, model)
    contrasts, margins = _rivals(space, post, draws, seed)
    n = len(ids)
    state = _Allocation(post.cov_after, post.model.offset_sd ** 2, post.model.noise_sd ** 2,
                        contrasts, margins)
    counts = (post.answered + post.pending).astype(float)
    chosen: list[int] = []
    for _ in range(k):
        gains = state.gains()
        # Among clips no rating helps, fewer ratings first, then the least certain.
        score = np.where(gains > 1e-9, gains, 0.0)
        fallback = -counts * 1e-6 + np.diag(state.joint)[:n] * 1e-9
        order = np.lexsort((-fallback, -score))
        pick = next(int(i) for i in order if int(i) not in chosen)
        chosen.append(pick)
        counts[pick] += 1
        state.observe(pick)
    return [ids[i] for i in chosen]
