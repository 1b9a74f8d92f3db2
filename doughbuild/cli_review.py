"""The reviewer's commands: `review`, `inspect`, `report`. Registered on the one `doughbuild`
app (cli.py), sharing its options, error handling and exit codes."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

import typer

from .cli import EXIT_FAILED, PIPELINE_OPT, _guard, app, err
from .config import UsageError
from .plan import Planner
from .project import Project, quality_flags


@app.command()
@_guard
def review(target: str = typer.Argument(..., help="EPISODE or EPISODE/STATE"),
           decision: Optional[str] = typer.Argument(None, help="accept | reject"),
           reason: Optional[str] = typer.Option(None, "--reason"),
           set_: list[str] = typer.Option([], "--set", help="STAGE.PARAM=VALUE for this target only."),
           pipeline: Path = PIPELINE_OPT, json_out: bool = typer.Option(False, "--json")):
    """Record a review decision in reviews.yaml; the next build and publish honour it."""
    from . import review as rv
    from .plan import _parse_sets

    if decision not in (None, "accept", "reject"):
        raise UsageError(f"decision '{decision}': expected accept or reject")
    if decision is None and not set_:
        raise UsageError("give accept, reject or at least one --set")
    proj = Project(pipeline)
    ep = target.split("/")[0]
    if ep not in proj.parts.episodes:
        raise UsageError(f"no episode '{ep}' in {proj.pipeline.path}")
    patch = {k: v for d in _parse_sets(set_, proj.pipeline) for k, v in d.items()}
    if patch:  # validate before writing, so reviews.yaml never holds a patch the build rejects
        Planner(proj.pipeline, proj.store, proj.parts, [], proj.extra + [(target, patch, f"review --set ({target})")])
    entry = rv.record(proj.pipeline, target, decision, reason, patch)
    if json_out:
        typer.echo(json.dumps(entry))
    else:
        typer.echo(f"recorded in {rv.path_for(proj.pipeline)}: {entry}")


@app.command()
@_guard
def inspect(episode: str = typer.Argument(..., help="Episode name."),
            state: Optional[str] = typer.Option(None, "--state", help="Only this state (default: all)."),
            stage: Optional[str] = typer.Option(None, "--stage", help="Only this stage."),
            all_: bool = typer.Option(False, "--all", help="Every stage of the strip (the default)."),
            out: Path = typer.Option(Path("inspect"), "--out", help="Folder for the PNGs."),
            pipeline: Path = PIPELINE_OPT, json_out: bool = typer.Option(False, "--json")):
    """Render PNGs of an episode's artifacts: the thesis figure 4.1 strip per state, top and side
    views with points in and out; the finger-width trace with key frames; camera skew."""
    from .inspect import inspect as render
    from .stageapi import describe

    proj = Project(pipeline)
    if episode not in proj.parts.episodes:
        raise UsageError(f"no episode '{episode}' in {proj.pipeline.path}")
    if stage and stage not in proj.pipeline.spec.stages:
        raise UsageError(f"no stage '{stage}'; stages are {proj.pipeline.order}")
    specs = proj.pipeline.spec.stages
    views = {st: specs[st].view for st in proj.pipeline.order if specs[st].view is not None}
    inputs = {st: dict(specs[st].inputs) for st in views}
    functions = {st: describe(specs[st].function) for st, v in views.items() if v.without}
    files = render(proj.store, episode, out, views, inputs, [state] if state else None,
                   None if (all_ or not stage) else [stage], functions)
    if json_out:
        typer.echo(json.dumps([str(f) for f in files]))
    else:
        typer.echo(f"wrote {len(files)} images to {out}")
    if not files:
        err(f"nothing to show for {episode}: build it first (doughbuild status)")
        raise typer.Exit(EXIT_FAILED)


@app.command()
@_guard
def report(out: Path = typer.Option(Path("report"), "--out", help="Folder for index.html and its files."),
           pipeline: Path = PIPELINE_OPT,
           thumbnails: bool = typer.Option(True, "--thumbnails/--no-thumbnails", help="Render PNG thumbnails.")):
    """Write a static HTML report (works offline): episodes x stages grid with errors, QA flags,
    timings, calibration residuals, thumbnails and a 3-D point-cloud viewer."""
    from .report import write_report

    proj = Project(pipeline)
    decisions = proj.planner().plan()
    specs = proj.pipeline.spec.stages
    views = {st: specs[st].view for st in proj.pipeline.order if specs[st].view is not None}
    page = write_report(proj.store, decisions, proj.pipeline.order, views, quality_flags(proj.store), out, thumbnails)
    typer.echo(f"wrote {page}")
