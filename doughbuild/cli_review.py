"""The reviewer's commands: `review`, `inspect`, `report`. Registered on the one `doughbuild`
app (cli.py), sharing its options, error handling and exit codes."""

from __future__ import annotations

import json
from contextlib import contextmanager
from pathlib import Path
from typing import Optional

import typer

from .cli import EXIT_FAILED, PIPELINE_OPT, _guard, app, err
from .config import UsageError
from .plan import Planner
from .project import Project, quality_flags


@contextmanager
def progress_bar(enabled: bool, total: int, label: str):
    """A rich progress bar on stderr; yields advance(item) (a no-op when disabled)."""
    if not enabled or total <= 0:
        yield lambda item="": None
        return
    with _bar(label, total) as (bar, task):
        yield lambda item="": bar.update(task, advance=1, item=str(item))


@contextmanager
def counted_bar(enabled: bool, label: str):
    """A bar for work that learns its size as it goes: yields update(done, total, item)."""
    if not enabled:
        yield lambda done, total, item="": None
        return
    with _bar(label, None) as (bar, task):
        yield lambda done, total, item="": bar.update(task, completed=done, total=total, item=str(item))


@contextmanager
def _bar(label: str, total):
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    with Progress(TextColumn(f"{label:<10}"), BarColumn(), MofNCompleteColumn(), TextColumn("{task.fields[item]}"),
                  TimeElapsedColumn(), console=Console(stderr=True), transient=False) as bar:
        yield bar, bar.add_task(label, total=total, item="")


def _views(proj: Project) -> dict:
    specs = proj.pipeline.spec.stages
    return {st: specs[st].view for st in proj.pipeline.order if specs[st].view is not None}


def _episode(proj: Project, ep: str) -> None:
    if ep not in proj.parts.episodes:
        import difflib

        near = difflib.get_close_matches(ep, list(proj.parts.episodes), n=3)
        raise UsageError(f"no episode '{ep}' in {proj.pipeline.path}" + (f"; did you mean {near}?" if near else ""))


# --- review -------------------------------------------------------------------------------

@app.command()
@_guard
def review(target: Optional[str] = typer.Argument(None, help="EPISODE or EPISODE/STATE"),
           decision: Optional[str] = typer.Argument(None, help="accept | reject"),
           reason: Optional[str] = typer.Option(None, "--reason"),
           set_: list[str] = typer.Option([], "--set", help="STAGE.PARAM=VALUE for this target only."),
           remove: bool = typer.Option(False, "--remove", help="Withdraw the target's accept/reject decision."),
           unset: list[str] = typer.Option([], "--unset", help="STAGE.PARAM: drop this --set of the target."),
           list_: bool = typer.Option(False, "--list", help="List the decisions and overrides in force "
                                      "(of TARGET and the states under it, if given)."),
           pipeline: Path = PIPELINE_OPT,
           json_out: bool = typer.Option(False, "--json", help="Machine-readable output on stdout.")):
    """Record a review decision in reviews.yaml; the next build and publish honour it.

    `review T accept|reject [--reason R]`, `review T/S --set STAGE.PARAM=VALUE`; `review T
    --remove` withdraws T's decision, `review T --unset STAGE.PARAM` drops one override;
    `review --list` shows what is in force."""
    from . import review as rv
    from .plan import _parse_sets

    proj = Project(pipeline)
    if list_:
        if decision or set_ or remove or unset or reason:
            raise UsageError("--list takes only an optional TARGET")
        rows = [r for r in rv.standing(rv.load(proj.pipeline))
                if target is None or r["target"] == target or r["target"].startswith(target.rstrip("/") + "/")]
        if json_out:
            typer.echo(json.dumps(rows))
            return
        if not rows:
            typer.echo(f"no decisions in force ({rv.path_for(proj.pipeline)})")
        for r in rows:
            what = [r["decision"]] if r["decision"] else []
            what += [f"--set {k}={json.dumps(v)}" for k, v in r["set"].items()]
            why = f"  reason: {r['reason']}" if r["reason"] else ""
            typer.echo(f"{r['target']:<18} {' '.join(what)}{why}  ({r['by']}, {r['at']})")
        return
    if target is None:
        raise UsageError("give a TARGET (EPISODE or EPISODE/STATE), or --list")
    if decision not in (None, "accept", "reject"):
        raise UsageError(f"decision '{decision}': expected accept or reject")
    if decision and remove:
        raise UsageError("--remove withdraws a decision; give it without accept or reject")
    if decision is None and not (set_ or remove or unset):
        raise UsageError("give accept, reject, --remove, or at least one --set or --unset")
    ep = target.split("/")[0]
    _episode(proj, ep)
    verdict, patches = rv.replay(rv.load(proj.pipeline))
    if remove and target not in verdict:
        hint = (f"; its overrides go with --unset {' '.join(sorted(patches[target]))}" if patches.get(target)
                else f" (decisions in force: {', '.join(sorted(verdict))})" if verdict else "")
        raise UsageError(f"{target} has no accept/reject decision to remove{hint}")
    missing = [k for k in unset if k not in patches.get(target, {})]
    if missing:
        have = sorted(patches.get(target, {}))
        raise UsageError(f"{target} has no --set {', '.join(missing)}" +
                         (f"; its overrides: {', '.join(have)}" if have else "; it has no overrides"))
    patch = {k: v for d in _parse_sets(set_, proj.pipeline) for k, v in d.items()}
    if patch:  # validate before writing, so reviews.yaml never holds a patch the build rejects
        Planner(proj.pipeline, proj.store, proj.parts, [], proj.extra + [(target, patch, f"review --set ({target})")])
    entry = rv.record(proj.pipeline, target, decision, reason, patch, remove=remove, unset=unset)
    if json_out:
        typer.echo(json.dumps(entry))
    else:
        typer.echo(f"recorded in {rv.path_for(proj.pipeline)}: {entry}")


# --- inspect ------------------------------------------------------------------------------

def _gripper(proj: Project) -> dict | None:
    """The finger description a dataset-level stage is given (its `gripper` parameter), if any."""
    specs = proj.pipeline.spec.stages
    for st in proj.pipeline.order:
        params = specs[st].params or {}
        if specs[st].partition == "dataset" and isinstance(params.get("gripper"), dict):
            return params["gripper"]
    return None


@app.command()
@_guard
def inspect(episode: str = typer.Argument(..., help="EPISODE or EPISODE/STATE."),
            state: Optional[str] = typer.Option(None, "--state", help="Only this state (default: all)."),
            stage: Optional[str] = typer.Option(None, "--stage", help="Only this stage."),
            all_: bool = typer.Option(False, "--all", help="Every stage of the strip (the default)."),
            out: Optional[Path] = typer.Option(None, "--out", help="Folder for the PNGs (default ./inspect)."),
            rerun: Optional[Path] = typer.Option(None, "--rerun", help="Write the episode as a Rerun recording "
                                                 "(FILE.rrd) instead of PNGs (with --out: as well)."),
            rerun_spawn: bool = typer.Option(False, "--rerun-spawn", help="Send the recording to a Rerun "
                                             "viewer started on this machine (needs a display)."),
            pipeline: Path = PIPELINE_OPT,
            json_out: bool = typer.Option(False, "--json", help="What was written, as JSON on stdout (no progress bar)."),
            quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress bar.")):
    """Render PNGs of an episode's artifacts, or a Rerun recording.

    The thesis figure 4.1 strip per state, top and side views with points in and out; the finger-width trace with key frames; camera skew. With
    --rerun FILE.rrd, the same as a Rerun recording."""
    from .inspect import episode_states
    from .stageapi import describe

    ep, _, st_part = episode.partition("/")
    if st_part and state and st_part != state:
        raise UsageError(f"{episode} names state {st_part} but --state says {state}")
    state = state or st_part or None
    if stage and all_:
        raise UsageError("give --stage S or --all, not both")
    proj = Project(pipeline)
    _episode(proj, ep)
    specs = proj.pipeline.spec.stages
    views = _views(proj)
    if stage and stage not in specs:
        raise UsageError(f"no stage '{stage}'; stages are {proj.pipeline.order}")
    if stage and stage not in views:
        raise UsageError(f"stage '{stage}' declares no view, so there is nothing to draw; stages with a view: "
                         f"{list(views)}")
    built = episode_states(proj.store, ep)
    if state is not None and state not in built:
        raise UsageError(f"no state '{state}' in {ep}" + (f"; its states are {', '.join(built)}" if built else
                                                           " (it has none built: doughbuild status)"))
    inputs = {st: dict(specs[st].inputs) for st in proj.pipeline.order}
    levels = {st: specs[st].partition for st in proj.pipeline.order}
    functions = {st: describe(specs[st].function) for st, v in views.items() if v.without}
    session = proj.parts.session_of(ep)
    states = [state] if state else None
    shown = None if (all_ or not stage) else [stage]
    n_states = len(states or built)
    result: dict = {}
    if rerun is not None or rerun_spawn:
        if rerun_spawn:
            _check_display()
        import importlib.util

        if importlib.util.find_spec("rerun") is None:
            raise UsageError("--rerun needs the rerun-sdk package (the project's review extra: pip install -e '.[review]'; "
                             "setup.sh installs it)")
        from .rrd import write_rrd

        rr_views = views if shown is None else {s: v for s, v in views.items() if s in shown or v.kind == "calibration"}
        with progress_bar(not (quiet or json_out), n_states, "rerun") as tick:
            info = write_rrd(proj.store, ep, rr_views, inputs, levels, session, path=rerun, spawn=rerun_spawn,
                             states=states, functions=functions, gripper=_gripper(proj), progress=tick)
        result["rerun"] = {"path": str(rerun) if rerun else None, **info}
        if not info["entities"]:
            err(f"nothing to show for {episode}: build it first (doughbuild status)")
            raise typer.Exit(EXIT_FAILED)
        if not json_out:
            n = sum(1 for e in info["entities"] if e.startswith("states/"))
            where = f"wrote {rerun}" if rerun else "sent to the viewer"
            k = len(info["states"])
            typer.echo(f"{where}: {k} state{'' if k == 1 else 's'}, {n} cloud and mesh entities, "
                       f"{len(info['entities'])} entities in all (open it with: rerun {rerun or ''})")
            for note in info["notes"]:
                err(f"note: {note}")
    files = []
    if out is not None or (rerun is None and not rerun_spawn):
        from .inspect import inspect as render

        out = out or Path("inspect")
        with progress_bar(not (quiet or json_out), n_states, "inspect") as tick:
            files = render(proj.store, ep, out, views, inputs, states, shown, functions, levels, session, tick)
        result["images"] = [str(f) for f in files]
        if not json_out:
            typer.echo(f"wrote {len(files)} images to {out}")
        if not files:
            if json_out:
                typer.echo(json.dumps(result))
            err(f"nothing to show for {episode}: build it first (doughbuild status)")
            raise typer.Exit(EXIT_FAILED)
    if json_out:
        typer.echo(json.dumps(result["images"] if set(result) == {"images"} else result))


def _check_display() -> None:
    import os
    import sys

    if sys.platform.startswith("linux") and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        raise UsageError("--rerun-spawn needs a display (no DISPLAY or WAYLAND_DISPLAY here); write a file with "
                         "--rerun FILE.rrd and open it where a viewer is installed: rerun FILE.rrd")


# --- report -------------------------------------------------------------------------------

@app.command()
@_guard
def report(out: Path = typer.Option(Path("report"), "--out", help="Folder for index.html and its files."),
           pipeline: Path = PIPELINE_OPT,
           thumbnails: bool = typer.Option(True, "--thumbnails/--no-thumbnails", help="Render PNG thumbnails."),
           json_out: bool = typer.Option(False, "--json", help="What was written, as JSON on stdout (no progress bar)."),
           quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress bar.")):
    """Write a static HTML report (works offline) of every episode and stage.

    Episodes x stages grid with errors, QA flags, timings, calibration residuals, review decisions, thumbnails and a 3-D point-cloud viewer."""
    from . import review as rv
    from .report import count_states, write_report

    proj = Project(pipeline)
    decisions = proj.planner().plan()
    views = _views(proj)
    reviews = rv.standing(rv.load(proj.pipeline))
    with progress_bar(not (quiet or json_out), count_states(decisions), "report") as tick:
        info = write_report(proj.store, decisions, proj.pipeline.order, views, quality_flags(proj.store), out,
                            thumbnails, reviews=reviews, progress=tick)
    if json_out:
        typer.echo(json.dumps({k: str(v) if isinstance(v, Path) else v for k, v in info.items()}))
    else:
        per = info["cloud_bytes"] / max(info["states"], 1)
        typer.echo(f"wrote {info['page']}: {info['states']} states; data.js {info['data_js_bytes'] / 1e3:.1f} kB, "
                   f"each state's clouds ({per / 1e3:.0f} kB) load when the viewer picks it")
