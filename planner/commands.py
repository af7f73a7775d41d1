"""Command-line commands contributed by the planner: plan, catalog and utilities."""

from __future__ import annotations

import json
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import click

from planner.catalogue import Catalogue, load_catalogue
from planner.common.method import TRANSITION_MODES
from planner.common.options import (
    DEFAULT_RATIOS_TEXT,
    number_list,
    objective_options,
    require_model,
    transitions_option,
)
from planner.generator import ALGORITHMS, plan_sequence
from planner.holds import INITIAL_HOLD
from planner.plan import (
    CATEGORY_RULE,
    NO_TRANSITIONS_NOTE,
    Plan,
    PlanChange,
    describe_sequence,
    plan_all,
    plan_changes,
)
from planner.recognition import RecognitionModel, load_recognition_model
from planner.timings import Timings, load_timings
from planner.utilities import (
    TABLE2_PATH,
    UtilityTable,
    active_utilities_path,
    install_utilities,
    installed_utilities,
    load_utilities,
)

ANALYSIS_TABLE = "utility_table.json"


@contextmanager
def _clear_errors() -> Iterator[None]:
    """Turn the planner's ValueErrors into click errors: message, exit code 1, no traceback."""
    try:
        yield
    except (ValueError, OSError) as exc:
        raise click.ClickException(str(exc)) from None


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
    mode = "" if plan.transitions == "measured" else ", transitions none"
    target = plan.property if plan.category is None \
        else f"{plan.property} ({' or '.join(plan.members)})"
    objective = "" if plan.objective == "utility" else ", objective recognition"
    lines = [f"{target} at ratio {plan.time_ratio:g}: utility {plan.utility:.2f}, "
             f"{plan.duration_s:.2f} s of {plan.time_limit_s:.2f} s "
             f"({plan.algorithm}, utilities {plan.utilities_source}, "
             f"timings {plan.timings_status}{mode}{objective})"]
    if plan.predicted_recognition is not None:
        confusions = ", ".join(f"{p} {v:.1%}" for p, v in plan.confusions) or "none"
        lines.append(f"  predicted recognition {plan.predicted_recognition:.1%} "
                     f"(model {plan.recognition_model}); top confusions: {confusions}")
    if plan.category is not None:
        lines.append(f"  ({CATEGORY_RULE})")
    if plan.transitions == "none":
        lines.append(f"  ({NO_TRANSITIONS_NOTE})")
    lines.append(f"  {'#':>2}  {'element':<34} {'stage':<10} {'reps':>4} {'utility':>8} "
                 f"{'seconds':>8}")
    hold = INITIAL_HOLD
    for i, e in enumerate(plan.elements, 1):
        if e.hold_in != hold:
            lines.append(f"      (regrasp {hold} -> {e.hold_in}: executed, not timed)")
        lines.append(f"  {i:>2}  {e.element:<34} {e.stage:<10} {e.repetitions:>4} "
                     f"{e.utility:>8.2f} {e.duration_s:>8.2f}")
        hold = e.hold_out
    return "\n".join(lines)


def _context(utilities: str | None) -> tuple[Catalogue, Timings, UtilityTable]:
    """Load catalogue, timings and the chosen utility table."""
    catalogue = load_catalogue()
    return catalogue, load_timings(), _table_from(utilities, catalogue)


def load_model_option(objective: str, model_path: str | None,
                      catalogue: Catalogue) -> RecognitionModel | None:
    """Return the --model file's model, refusing --objective recognition without one."""
    require_model(objective, model_path)
    return None if model_path is None else load_recognition_model(model_path, catalogue)


def _mode_differences(plans: list[Plan], others: list[Plan]) -> list[str]:
    """Return lines naming the plans whose sequence differs between the two modes."""
    lines = []
    for a, b in zip(plans, others, strict=True):
        if a.sequence() != b.sequence():
            lines.append(f"  {a.property} at ratio {a.time_ratio:g}:\n"
                         f"    {a.transitions:<8} {describe_sequence(a)} "
                         f"(utility {a.utility:.2f})\n"
                         f"    {b.transitions:<8} {describe_sequence(b)} "
                         f"(utility {b.utility:.2f})")
    return lines


@click.command("plan")
@click.option("--property", "property_", metavar="NAME", help="Property to convey, e.g. hot.")
@click.option("--category", metavar="GROUP",
              help="Plan for a property group of the catalogue instead, e.g. temperature "
                   "(hot or cold). Under --objective utility an element's utility for the "
                   "group is the mean over the members (unrated counts 0): the expected "
                   "utility when the hazard is any member, and additive, so the plan is "
                   "still proven optimal; under --objective recognition the group's "
                   "probability is the sum of its members'.")
@click.option("--ratio", type=float, help="Time ratio (allowed / default duration), >= 1.")
@click.option("--all", "all_", is_flag=True,
              help="Plan every property (or the --category) at every ratio.")
@click.option("--ratios", default=DEFAULT_RATIOS_TEXT, show_default=True,
              help="Ratios for --all, comma-separated.")
@click.option("--algorithm", type=click.Choice(ALGORITHMS), default="exact", show_default=True,
              help="exact: the fast search (branch and bound under --objective recognition); "
                   "dfs: enumerate every sequence that fits (the reference).")
@click.option("--utilities", "utilities", metavar="FILE",
              help="Utility table JSON (default: the active installed table, else Table II).")
@transitions_option
@objective_options
@click.option("--json", "as_json", is_flag=True, help="Print JSON instead of a table.")
def plan(property_: str | None, category: str | None, ratio: float | None, all_: bool,
         ratios: str, algorithm: str, utilities: str | None, transitions: str, objective: str,
         model_path: str | None, as_json: bool) -> None:
    """Plan the best key-element sequence for a property (or a group) and time ratio."""
    if property_ and category:
        raise click.UsageError("Give --property or --category, not both.")
    if all_ and (property_ or ratio is not None):
        raise click.UsageError("--all plans every property and ratio; "
                               "drop --property/--ratio or drop --all.")
    if not all_ and ((property_ is None and category is None) or ratio is None):
        raise click.UsageError("Give --property and --ratio, or --all "
                               "(--category GROUP instead of --property plans a group).")
    with _clear_errors():
        catalogue, timings, table = _context(utilities)
        model = load_model_option(objective, model_path, catalogue)
        if all_:
            values = number_list(ratios, "--ratios", required=True, what="ratio")
            plans = plan_all(None, values, table, transitions, algorithm,
                             catalogue=catalogue, timings=timings, objective=objective,
                             model=model, category=category)
        else:
            assert ratio is not None
            plans = [plan_sequence(property_, ratio, algorithm=algorithm, catalogue=catalogue,
                                   timings=timings, utilities=table, transitions=transitions,
                                   objective=objective, model=model, category=category)]
        differences: list[str] = []
        if all_ and not as_json:
            other = next(m for m in TRANSITION_MODES if m != transitions)
            differences = _mode_differences(plans, plan_all(
                None, values, table, other, algorithm, catalogue=catalogue, timings=timings,
                objective=objective, model=model, category=category))
    if as_json:
        payload: Any = [p.to_dict() for p in plans] if all_ else plans[0].to_dict()
        click.echo(json.dumps(payload, indent=2))
        return
    click.echo("\n\n".join(_plan_rows(p) for p in plans))
    if all_:
        if differences:
            click.echo(f"\n{len(differences)} plan(s) differ between --transitions measured "
                       f"and --transitions none:")
            click.echo("\n".join(differences))
        else:
            click.echo("\nNo plan differs between --transitions measured and none.")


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
@click.option("--allow-simulated", is_flag=True,
              help="Install a table derived from simulated participants (refused otherwise).")
def update(from_dir: Path, allow_simulated: bool) -> None:
    """Install DIR/utility_table.json from the analysis as the active utility table."""
    source = from_dir / ANALYSIS_TABLE
    if not source.is_file():
        raise click.ClickException(f"{source} not found: run the analysis first, it writes "
                                   f"{ANALYSIS_TABLE} into its output folder")
    with _clear_errors():
        target = install_utilities(source, allow_simulated=allow_simulated)
        table = load_utilities(target)
    click.echo(f"Installed {target.name} (active): {_describe(table)}")
    if table.provenance.simulated:
        click.echo(f"Note: this table comes from {table.provenance.simulated_participants} "
                   f"simulated participant(s), installed because of --allow-simulated.")


def _carried(change: PlanChange) -> str:
    """Return a note on the carried-over entries the new plan relies on, or ''."""
    if not change.carried_over:
        return ""
    steps = ", ".join(f"{n} x{k}" if k > 1 else n for n, k in change.carried_over)
    return f"\n  relies on carried-over (not measured) utilities: {steps}"


def format_changes(changes: list[PlanChange]) -> str:
    """Return plan changes as text: sequence changes, utility-only ones, then counts."""
    sequence = [c for c in changes if c.kind == "sequence"]
    utility = [c for c in changes if c.kind == "utility"]
    unchanged = [c for c in changes if c.kind == "unchanged" and c.carried_over]
    lines = [f"{c.property} at ratio {c.time_ratio:g}:\n  old: {c.side('old')}\n"
             f"  new: {c.side('new')}{_carried(c)}" for c in sequence]
    if utility:
        lines.append("Utility changes only (same sequence):")
        lines.extend(f"  {c.property} at ratio {c.time_ratio:g}: {describe_sequence(c.new)}, "
                     f"utility {c.old.utility:.2f} -> {c.new.utility:.2f}{_carried(c)}"
                     for c in utility if c.old is not None and c.new is not None)
    if unchanged:
        lines.append("Unchanged plans relying on carried-over utilities:")
        lines.extend(f"  {c.property} at ratio {c.time_ratio:g}{_carried(c)}"
                     for c in unchanged)
    lines.append(f"{len(sequence)} plan(s) change." if sequence else "No plan changes.")
    if utility:
        lines.append(f"{len(utility)} plan(s) change in utility only.")
    return "\n".join(lines)


@utilities.command("diff")
@click.argument("old")
@click.argument("new")
@click.option("--ratios", default=DEFAULT_RATIOS_TEXT, show_default=True)
@transitions_option
def diff(old: str, new: str, ratios: str, transitions: str) -> None:
    """List every property x ratio whose plan sequence changes from table OLD to table NEW."""
    with _clear_errors():
        catalogue, timings = load_catalogue(), load_timings()
        tables = [_table_from(spec, catalogue) for spec in (old, new)]
        values = number_list(ratios, "--ratios", required=True, what="ratio")
        changes = plan_changes(tables[0], tables[1], values, transitions=transitions,
                               catalogue=catalogue, timings=timings, include_unchanged=True)
    click.echo(format_changes(changes))
