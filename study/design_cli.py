"""`propcomm study design`: the trial orders the first arrivals get, and how balanced they are."""

from __future__ import annotations

import json
from collections import defaultdict
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import click

from planner.common.options import number_list
from study.design import PROPERTIES, Trial
from study.participant.assignment import least_filled_row
from study.trial_types import KINDS, trial_type

Clip = dict[str, Any]

#: The clip fields a design reads.
DESIGN_FIELDS = ("id", "kind", "property", "element", "repetitions", "time_ratio")

#: The fields of each trial in the JSON output.
TRIAL_FIELDS = ("clip_id", "property", "element", "repetitions", "time_ratio",
                "catch_expected", "catch_instruction")


def arrival_rows(rows: int, participants: int) -> list[int]:
    """Return the design rows the first arrivals get, assigned as the server assigns them."""
    # Least-filled row, lowest index on ties, every lease held: what `join` does when
    # nobody abandons, with the server's own function.
    fill: dict[int, int] = {}
    out = []
    for _ in range(participants):
        row = least_filled_row(fill, rows)
        fill[row] = fill.get(row, 0) + 1
        out.append(row)
    return out


@dataclass(frozen=True)
class Arrival:
    """One of the first arrivals: their number (1 = first), design row and trial list."""

    participant: int
    row: int
    trials: list[Trial]

    def to_dict(self) -> dict[str, Any]:
        """Return the arrival as the JSON output shows it."""
        return {
            "participant": self.participant,
            "row": self.row,
            "trials": [{name: getattr(t, name) for name in TRIAL_FIELDS} for t in self.trials],
        }


def first_arrivals(kind: str, clips: Sequence[Clip], participants: int,
                   catch_trials: int = 0, key: str = "") -> list[Arrival]:
    """Return the design row and ordered trials of each of the first arrivals."""
    declared = trial_type(kind)
    return [
        Arrival(number, row, declared.trials(clips, row, catch_trials, key))
        for number, row in enumerate(arrival_rows(declared.rows(clips), participants), start=1)
    ]


@dataclass(frozen=True)
class Balance:
    """Mean relative positions over participants: of each block, and of each clip in its block."""

    block_field: str
    blocks: dict[str, float]
    clips: dict[str, float]
    clip_block: dict[str, str]

    @property
    def worst_clip(self) -> tuple[str, float]:
        """Return the clip whose mean position lies farthest from the block's middle."""
        clip = max(self.clips, key=lambda c: (abs(self.clips[c] - 0.5), c))
        return clip, self.clips[clip]

    @property
    def clip_range(self) -> tuple[float, float]:
        """Return the lowest and highest mean position of a clip within its block."""
        return min(self.clips.values()), max(self.clips.values())


def _relative(index: int, size: int) -> float:
    """Return a 0-based position as a fraction of its run (0 first, 1 last; 0.5 alone)."""
    return index / (size - 1) if size > 1 else 0.5


def _label(value: Any) -> str:
    """Return a block value as text (a ratio as 1.5, a property as its name)."""
    return f"{value:g}" if isinstance(value, float) else str(value)


def balance(kind: str, orders: Sequence[Sequence[Trial]]) -> Balance:
    """Measure positions over participants' trial lists, leaving catch trials out."""
    field = trial_type(kind).block
    block_pos: dict[str, list[float]] = defaultdict(list)
    clip_pos: dict[str, list[float]] = defaultdict(list)
    clip_block: dict[str, str] = {}
    for trials in orders:
        runs: list[tuple[str, list[str]]] = []
        for t in trials:
            if t.catch_expected is not None:
                continue
            key = _label(getattr(t, field))
            if not runs or runs[-1][0] != key:
                runs.append((key, []))
            runs[-1][1].append(t.clip_id)
        for b, (key, ids) in enumerate(runs):
            block_pos[key].append(_relative(b, len(runs)))
            for i, clip_id in enumerate(ids):
                clip_pos[clip_id].append(_relative(i, len(ids)))
                clip_block[clip_id] = key
    # Blocks in the kind's own order (published property order, ratios ascending), and
    # clips by block, so two summaries of one clip set line up.
    first = {key: i for i, key in enumerate(_block_order(field, orders))}
    blocks = sorted(block_pos, key=lambda k: first[k])
    clips = sorted(clip_pos, key=lambda c: (first[clip_block[c]], c))
    return Balance(
        block_field=field,
        blocks={k: sum(block_pos[k]) / len(block_pos[k]) for k in blocks},
        clips={c: sum(clip_pos[c]) / len(clip_pos[c]) for c in clips},
        clip_block=clip_block,
    )


def _block_order(field: str, orders: Sequence[Sequence[Trial]]) -> list[str]:
    """Return the block labels in the order of their values (properties as published)."""
    values = {getattr(t, field) for trials in orders for t in trials}
    rank = {p: i for i, p in enumerate(PROPERTIES)}

    def key(value: Any) -> tuple[float, str]:
        """Sort properties by the published order and numbers by value."""
        if isinstance(value, int | float):
            return float(value), ""
        return float(rank.get(value, len(rank))), str(value)

    return [_label(v) for v in sorted(values, key=key)]


def manifest_clips(path: str | Path, kind: str) -> list[Clip]:
    """Return the clips of one kind in a clip manifest, as a study would store them."""
    from study.manifest import clip_record, load_manifest

    manifest = load_manifest(path)
    clips = [
        {name: clip_record(c)[name] for name in DESIGN_FIELDS}
        for c in manifest.clips if trial_type(kind).shows(c)
    ]
    if not clips:
        raise ValueError(f"{manifest.path}: no {kind} clips")
    return clips


def catalogue_clips(kind: str, ratios: Sequence[float] | None = None,
                    utilities: str | None = None) -> list[Clip]:
    """Return the clips the render set of this kind would produce, without rendering."""
    jobs = trial_type(kind).render_set(ratios, utilities)
    return [{name: getattr(job, name) for name in DESIGN_FIELDS} for job in jobs]


def summary_lines(kind: str, clips: Sequence[Clip], arrivals: Sequence[Arrival],
                  result: Balance, catch_trials: int) -> list[str]:
    """Return the plain-text balance summary of a design's first arrivals."""
    declared = trial_type(kind)
    rows = declared.rows(clips)
    n = len(arrivals)
    used = sorted({a.row for a in arrivals})
    low, high = result.clip_range
    worst, worst_pos = result.worst_clip
    name = result.block_field.replace("_", " ")
    lines = [
        f"{kind} design: {len(clips)} clips in {len(result.blocks)} blocks (one per {name}), "
        f"{rows} design rows; blocks and clips sit at mean position 0.50 after every "
        f"multiple of {declared.balance_unit(clips)} arrivals",
        f"first {n} arrivals: {len(used)} distinct rows"
        + (f", {catch_trials} catch trials each" if catch_trials else "")
        + f", {len(arrivals[0].trials)} trials per participant",
        "",
        "mean position of each block in the session (0 = first, 1 = last):",
    ]
    lines += [f"  {key:<12} {pos:.2f}" for key, pos in result.blocks.items()]
    lines += ["", "mean position of each clip within its block (0 = first, 1 = last):"]
    width = max(len(c) for c in result.clips)
    lines += [f"  {clip:<{width}}  {pos:.2f}" for clip, pos in result.clips.items()]
    lines += [
        "",
        f"clips within their blocks: {low:.2f} .. {high:.2f}; worst clip {worst} at "
        f"{worst_pos:.2f} ({abs(worst_pos - 0.5):.2f} from the middle)",
    ]
    return lines


@click.command("design")
@click.option("--kind", required=True, type=click.Choice(KINDS), help="Study kind.")
@click.option("--clips", "manifest", type=click.Path(dir_okay=False, path_type=Path),
              help="Clip manifest (manifest.json of a rendered set).")
@click.option("--from-catalogue", is_flag=True,
              help="Use the clips the render set would produce from the catalogue and the "
                   "active utility table, without rendering.")
@click.option("--ratios", help="With --from-catalogue and recognition: comma-separated time "
                               "ratios (default 1,1.5,2,2.5,3).")
@click.option("--utilities", metavar="FILE",
              help="With --from-catalogue: this utility table instead of the active one.")
@click.option("--participants", required=True, type=click.IntRange(min=1),
              help="How many arrivals to show (each gets the least-filled design row).")
@click.option("--catch-trials", default=0, show_default=True, type=click.IntRange(min=0),
              help="Catch trials per participant.")
@click.option("--stimulus-key", "key", default="", metavar="KEY",
              help="The study's secret stimulus key, which keys its orders (default: an "
                   "empty key, whose orders are as balanced as any study's but no study's).")
@click.option("--json", "as_json", is_flag=True,
              help="Print the trial orders as JSON instead of the balance summary.")
def design_command(kind: str, manifest: Path | None, from_catalogue: bool, ratios: str | None,
                   utilities: str | None, participants: int, catch_trials: int, key: str,
                   as_json: bool) -> None:
    """Show the trial orders the first arrivals of a study would get, and their balance."""
    if manifest is not None and from_catalogue:
        raise click.UsageError("Give --clips MANIFEST or --from-catalogue, not both.")
    if manifest is None and not from_catalogue:
        raise click.UsageError("Give --clips MANIFEST or --from-catalogue.")
    if manifest is not None and (ratios is not None or utilities is not None):
        raise click.UsageError("--ratios and --utilities go with --from-catalogue.")
    values = (None if ratios is None
              else number_list(ratios, "--ratios", required=True, what="ratio"))
    try:
        clips = (manifest_clips(manifest, kind) if manifest is not None
                 else catalogue_clips(kind, values, utilities))
        arrivals = first_arrivals(kind, clips, participants, catch_trials, key)
    except ValueError as exc:
        raise click.ClickException(str(exc)) from None
    if as_json:
        click.echo(json.dumps([a.to_dict() for a in arrivals], indent=2))
        return
    result = balance(kind, [a.trials for a in arrivals])
    for line in summary_lines(kind, clips, arrivals, result, catch_trials):
        click.echo(line)
