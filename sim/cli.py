"""`propcomm export`: simulated motions and the scene, for a real robot."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import click

if TYPE_CHECKING:
    from planner.plan import Plan


@click.group()
def export() -> None:
    """Export simulated motions for a real robot."""


@export.command("motion")
@click.option("--property", "property_", metavar="P", help="Property of the plan to export.")
@click.option("--ratio", type=float, metavar="R", help="Time ratio of the plan (>= 1).")
@click.option("--plan", "plan_file", type=click.Path(exists=True, dir_okay=False,
                                                     path_type=Path),
              help="Export this plan JSON instead of planning.")
@click.option("--all", "every", is_flag=True,
              help="Every catalogue element at every repetition count, and every regrasp, "
                   "one motion each.")
@click.option("--format", "fmt", required=True,
              type=click.Choice(["play_motion2", "mcap", "csv"]),
              help="play_motion2 YAML, ROS 2 MCAP (JointState), or CSV.")
@click.option("-o", "--output", required=True, type=click.Path(path_type=Path),
              help="File to write; with --all and mcap or csv, a folder (one file a motion).")
@click.option("--utilities", metavar="FILE", help="Utility table the planner uses.")
@click.option("--transitions", type=click.Choice(["measured", "none"]), default="measured",
              show_default=True, help="Plan with measured regrasps, or none (as published).")
@click.option("--joints", metavar="NAMES",
              help="Comma-separated joints to export (default: torso, head, arms, hands).")
@click.option("--rate", "rate_hz", type=float, default=None, metavar="HZ",
              help="Points per second for play_motion2 (default 10) and csv (default: every "
                   "simulated sample); mcap always has every sample.")
@click.option("--approach-and-reset", "bracket", is_flag=True,
              help="With a plan: also write propcomm_approach (from PAL's home pose) before "
                   "it and the reset after it (--all always writes them).")
def motion_cmd(property_: str | None, ratio: float | None, plan_file: Path | None,
               every: bool, fmt: str, output: Path, utilities: str | None, transitions: str,
               joints: str | None, rate_hz: float | None, bracket: bool) -> None:
    """Write a plan (or every element) as robot joint trajectories."""
    from sim import export_motion as em

    chosen = [j.strip() for j in joints.split(",") if j.strip()] if joints else None
    try:
        em.check_rate(rate_hz)
        if every:
            if property_ or ratio is not None or plan_file:
                raise click.UsageError("--all exports every element: drop --property, "
                                       "--ratio and --plan")
        elif plan_file is None:
            if property_ is None or ratio is None:
                raise click.UsageError("Give --property and --ratio, --plan PLAN.json, "
                                       "or --all.")
            em.check_property(property_)
            em.check_ratio(ratio)
        exporter, kin = em.open_exporter(chosen)
        try:
            if every:
                motions = exporter.every_element()
            else:
                plan = _plan(property_, ratio, plan_file, utilities, transitions)
                motions = (exporter.plan_with_approach_and_reset(plan) if bracket
                           else [exporter.plan(plan)])
            paths = em.write_motions(motions, fmt, output, rate_hz, exporter.limits)
        finally:
            kin.close()
    except (em.MotionExportError, ValueError) as exc:
        raise click.ClickException(f"nothing written: {exc}") from None
    where = paths[0] if len(paths) == 1 else f"{len(paths)} files in {output}"
    click.echo(f"{where}: {len(motions)} motion{'s' if len(motions) > 1 else ''}, "
               f"{len(motions[0].joints)} joints, "
               + (f"{motions[0].key} {motions[0].duration_s:.2f} s" if len(motions) == 1
                  else f"{sum(m.duration_s for m in motions):.1f} s in all"))
    for key, reason in exporter.no_reset.items():
        click.echo(f"  no reset after {key} (put the box back by hand): {reason}", err=True)
    for m in motions:
        if m.clamped:
            click.echo(f"  {m.key}: held at the soft limit of " + ", ".join(
                f"{n} (overshot by {v:.2g})" for n, v in m.clamped.items()), err=True)


@export.command("scene")
@click.option("-o", "--output", required=True, type=click.Path(dir_okay=False, path_type=Path),
              help="MoveIt .scene file to write (table and box in base_footprint).")
def scene_cmd(output: Path) -> None:
    """Write the table and the box as a MoveIt scene, in the robot's base_footprint frame."""
    from planner.common.files import atomic_write_text
    from sim.export_motion import moveit_scene

    if output.suffix != ".scene":
        raise click.ClickException(f"nothing written: {output} must end in .scene (MoveIt's "
                                   f"scene text format)")
    path = atomic_write_text(output, moveit_scene())
    click.echo(f"{path}: table and box in base_footprint (see docs/robot.md to place the "
               f"robot relative to the table)")


def _plan(property_: str | None, ratio: float | None, plan_file: Path | None,
          utilities: str | None, transitions: str) -> Plan:
    """Return the plan to export: loaded from a file, or planned now."""
    from planner.catalogue import load_catalogue
    from planner.generator import plan_sequence
    from planner.plan import load_plan
    from planner.timings import load_timings
    from planner.utilities import load_utilities

    if plan_file is not None:
        return load_plan(plan_file)
    assert property_ is not None and ratio is not None
    catalogue = load_catalogue()
    return plan_sequence(property_, ratio, catalogue=catalogue, timings=load_timings(),
                         utilities=load_utilities(utilities, catalogue),
                         transitions=transitions)

