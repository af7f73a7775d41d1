"""Command-line commands contributed by the planner: plan, catalog and utilities."""

from __future__ import annotations

import json
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import click

from planner.catalogue import Catalogue, load_catalogue
from planner.generator import ALGORITHMS, PlanningError, plan_sequence
from planner.plan import Plan
from planner.timings import Timings, load_timings
from planner.utilities import (
    TABLE2_PATH,
    UtilityTable,
    active_utilities_path,
    install_utilities,
    installed_utilities,
    load_utilities,
)

DEFAULT_RATIOS = "1,1.5,2,2.5,3"
ANALYSIS_TABLE = "utility_table.json"


@contextmanager
def _clear_errors() -> Iterator[None]:
    """Turn the planner's ValueErrors into click errors: message, exit code 1, no traceback."""
    try:
        yield
    except (ValueError, OSError) as exc:
        raise click.ClickException(str(exc)) from None


def _ratios(text: str) -> list[float]:
    """Parse a comma-separated list of time ratios."""
    try:
        ratios = [float(part) for part in text.split(",") if part.strip()]
    except ValueError:
        raise click.BadParameter(f"must be numbers separated by commas, got {text!r}",
                                 param_hint="--ratios") from None
    if not ratios:
        raise click.BadParameter("must name at least one ratio", param_hint="--ratios")
    return ratios


def _table_from(spec: str | None, catalogue: Catalogue) -> UtilityTable:
    """Load a utility table from a path, 'active', 'table2', or the default (None)."""
    if spec == "table2":
        return load_utilities(TABLE2_PATH, catalogue)
    if spec == "active":
        active = active_utilities_path()
        if active is None:
            raise click.ClickException("No utility table is installed; 'active' is Table II. "
                                       "Install one with `propcomm utilities update --from DIR`.")
        return load_utilities(active, catalogue)
    return load_utilities(spec, catalogue)


def _plan_rows(plan: Plan) -> str:
    """Return a plan as a readable table."""
    lines = [f"{plan.property} at ratio {plan.time_ratio:g}: utility {plan.utility:.2f}, "
             f"{plan.duration_s:.2f} s of {plan.time_limit_s:.2f} s "
             f"({plan.algorithm}, utilities {plan.utilities_source}, "
             f"timings {plan.timings_status})"]
    lines.append(f"  {'#':>2}  {'element':<34} {'stage':<10} {'reps':>4} {'utility':>8} "
                 f"{'seconds':>8}")
    for i, e in enumerate(plan.elements, 1):
        lines.append(f"  {i:>2}  {e.element:<34} {e.stage:<10} {e.repetitions:>4} "
                     f"{e.utility:>8.2f} {e.duration_s:>8.2f}")
    return "\n".join(lines)


def _context(utilities: str | None) -> tuple[Catalogue, Timings, UtilityTable]:
    """Load catalogue, timings and the chosen utility table."""
    catalogue = load_catalogue()
    return catalogue, load_timings(), _table_from(utilities, catalogue)


@click.command("plan")
@click.option("--property", "property_", metavar="NAME", help="Property to convey, e.g. hot.")
@click.option("--ratio", type=float, help="Time ratio (allowed / default duration), >= 1.")
@click.option("--all", "all_", is_flag=True, help="Plan every property at every ratio.")
@click.option("--ratios", default=DEFAULT_RATIOS, show_default=True,
              help="Ratios for --all, comma-separated.")
@click.option("--algorithm", type=click.Choice(ALGORITHMS), default="exact", show_default=True)
@click.option("--utilities", "utilities", metavar="FILE",
              help="Utility table JSON (default: the active installed table, else Table II).")
@click.option("--json", "as_json", is_flag=True, help="Print JSON instead of a table.")
def plan(property_: str | None, ratio: float | None, all_: bool, ratios: str, algorithm: str,
         utilities: str | None, as_json: bool) -> None:
    """Plan the highest-utility key-element sequence for a property and time ratio."""
    if all_ and (property_ or ratio is not None):
        raise click.UsageError("--all plans every property and ratio; "
                               "drop --property/--ratio or drop --all.")
    if not all_ and (property_ is None or ratio is None):
        raise click.UsageError("Give --property and --ratio, or --all.")
    with _clear_errors():
        catalogue, timings, table = _context(utilities)
        if all_:
            requests = [(p, r) for p in table.properties for r in _ratios(ratios)]
        else:
            assert property_ is not None and ratio is not None
            requests = [(property_, ratio)]
        # Largest ratio first: exact then answers the smaller ones from its cached front.
        made = {(p, r): plan_sequence(p, r, algorithm=algorithm, catalogue=catalogue,
                                      timings=timings, utilities=table)
                for p, r in sorted(set(requests), key=lambda q: -q[1])}
        plans = [made[q] for q in requests]
    if as_json:
        payload: Any = [p.to_dict() for p in plans] if all_ else plans[0].to_dict()
        click.echo(json.dumps(payload, indent=2))
    else:
        click.echo("\n\n".join(_plan_rows(p) for p in plans))


@click.command("catalog")
@click.option("--utilities", "utilities", metavar="FILE",
              help="Utility table JSON (default: the active installed table, else Table II).")
@click.option("--json", "as_json", is_flag=True, help="Print JSON instead of a table.")
def catalog(utilities: str | None, as_json: bool) -> None:
    """Show every property's key elements with utilities, durations and hold states."""
    with _clear_errors():
        catalogue, timings, table = _context(utilities)
    elements: list[dict[str, Any]] = []
    for prop in table.properties:
        rows = table.elements(prop)
        for m in catalogue.motions:
            if m.name not in rows:
                continue
            elements.append({
                "property": prop, "element": m.name, "motion": m.id, "stage": m.stage,
                "repeatable": m.repeatable, "utilities": list(rows[m.name][:m.max_repetitions]),
                "durations_s": list(timings.motions[m.name]), "hold_in": list(m.hold_in),
                "hold_out": m.hold_out})
    transitions = [{"transition": t.id, "from": t.from_hold, "to": t.to_hold,
                    "duration_s": timings.transition(t.from_hold, t.to_hold)}
                   for t in catalogue.transitions]
    default_s = timings.default_duration(catalogue.default_sequence)
    if as_json:
        click.echo(json.dumps({"default_duration_s": default_s, "timings_status": timings.status,
                               "utilities_source": table.source_label, "elements": elements,
                               "transitions": transitions}, indent=2))
        return

    def cells(values: list[Any], fmt: Callable[[Any], str]) -> str:
        return " ".join(f"{fmt(v):>5}" for v in values)

    click.echo(f"Default sequence {' + '.join(catalogue.default_sequence)}: {default_s:.2f} s "
               f"(timings {timings.status}, utilities {table.source_label})")
    holds = [f"{','.join(e['hold_in'])} -> {e['hold_out']}" for e in elements]
    width = max([len("hold in -> out"), *map(len, holds)])
    name_width = max([len("element"), *(len(e["element"]) for e in elements)])
    click.echo(f"{'property':<9} {'element':<{name_width}} {'stage':<9} "
               f"{'hold in -> out':<{width}} utility by reps / seconds by reps")
    for e, hold in zip(elements, holds, strict=True):
        u = cells(e["utilities"], lambda v: "-" if v is None else f"{v:.2f}")
        d = cells(e["durations_s"], lambda v: f"{v:.1f}")
        click.echo(f"{e['property']:<9} {e['element']:<{name_width}} {e['stage']:<9} "
                   f"{hold:<{width}} {u} / {d}")
    click.echo("\nTransitions:")
    for t in transitions:
        click.echo(f"  {t['from']:>12} -> {t['to']:<12} {t['duration_s']:.2f} s")


@click.group("utilities")
def utilities() -> None:
    """List, show, install and compare utility tables."""


def _describe(table: UtilityTable) -> str:
    """Return one line of provenance."""
    p = table.provenance
    # The free-text note is for readers of the file, too long for one line.
    extra = "".join(f", {k}: {v}" for k, v in p.extra.items() if k != "note")
    return f"{p.source} ({p.date}, n={p.n}, {p.method}{extra})"


@utilities.command("list")
def list_tables() -> None:
    """List the published table and every installed one, marking the active table."""
    with _clear_errors():
        active = active_utilities_path()
        catalogue = load_catalogue()
        table2 = load_utilities(TABLE2_PATH, catalogue)
        click.echo(f"{' ' if active else '*'} table2  {_describe(table2)}")
        for path in installed_utilities():
            mark = "*" if active is not None and path == active else " "
            click.echo(f"{mark} {path.name}  {_describe(load_utilities(path, catalogue))}")


@utilities.command("show")
@click.argument("file", required=False)
def show(file: str | None) -> None:
    """Print a utility table (default: the one the planner uses; or 'active'/'table2')."""
    with _clear_errors():
        table = _table_from(file, load_catalogue())
    click.echo(f"{table.source_label}: {_describe(table)}")
    for prop in table.properties:
        click.echo(f"\n{prop}")
        for element, values in table.elements(prop).items():
            cells = " ".join("    -" if v is None else f"{v:5.2f}" for v in values)
            click.echo(f"  {element:<34} {cells}")


@utilities.command("update")
@click.option("--from", "from_dir", required=True, metavar="DIR",
              type=click.Path(file_okay=False, path_type=Path),
              help=f"Analysis output folder holding {ANALYSIS_TABLE}.")
def update(from_dir: Path) -> None:
    """Install DIR/utility_table.json from the analysis as the active utility table."""
    source = from_dir / ANALYSIS_TABLE
    if not source.is_file():
        raise click.ClickException(f"{source} not found: run the analysis first, it writes "
                                   f"{ANALYSIS_TABLE} into its output folder")
    with _clear_errors():
        target = install_utilities(source)
        table = load_utilities(target)
    click.echo(f"Installed {target.name} (active): {_describe(table)}")


@utilities.command("diff")
@click.argument("old")
@click.argument("new")
@click.option("--ratios", default=DEFAULT_RATIOS, show_default=True)
def diff(old: str, new: str, ratios: str) -> None:
    """List every property x ratio whose plan changes from table OLD to table NEW."""
    with _clear_errors():
        catalogue, timings = load_catalogue(), load_timings()
        tables = [_table_from(spec, catalogue) for spec in (old, new)]
        changes = 0
        properties = list(dict.fromkeys([*tables[0].properties, *tables[1].properties]))
        for prop in properties:
            for ratio in _ratios(ratios):
                plans: list[Plan | str] = []
                for table in tables:
                    if prop not in table.properties:
                        plans.append("(property not in table)")
                        continue
                    try:
                        plans.append(plan_sequence(prop, ratio, catalogue=catalogue,
                                                   timings=timings, utilities=table))
                    except PlanningError as exc:
                        plans.append(f"(no plan: {exc})")
                shown = [p if isinstance(p, str) else
                         f"{' + '.join(_step(e) for e in p.key_elements())} "
                         f"(utility {p.utility:.2f})" for p in plans]
                if shown[0] != shown[1]:
                    changes += 1
                    click.echo(f"{prop} at ratio {ratio:g}:\n  old: {shown[0]}\n"
                               f"  new: {shown[1]}")
    click.echo(f"{changes} plan(s) change." if changes else "No plan changes.")


def _step(element: Any) -> str:
    """Return 'name xK' for repeated elements, else the name."""
    return f"{element.element} x{element.repetitions}" if element.repetitions > 1 \
        else element.element


commands: list[click.Command] = [plan, catalog, utilities]
