"""The doughbuild command line.

Exit codes: 0 success; 1 some units failed (or a check found problems); 2 bad
specification or usage; 3 the store is locked and --no-wait was given; 4 `verify` found
corrupt artifacts; 5 `bag` was given a damaged recording; 130 interrupted (Ctrl-C; what was
committed is kept).
"""

from __future__ import annotations

import json
import os
import time
from collections import Counter, defaultdict
from fnmatch import fnmatchcase
from pathlib import Path
from typing import Optional

# Before pydantic loads (where it does: a pipeline file not validated before, a stage's
# parameters): looking for plugins reads every installed distribution's metadata (16-20 ms).
os.environ.setdefault("PYDANTIC_DISABLE_PLUGINS", "__all__")

import typer

from .config import SpecError, UsageError, load
from .lock import LockBusy, StoreNotWritable
from .partitions import discover
from .plan import render_plan, status_word
from .executors import parse_scheduler
from .project import Project, build_locked, can_write, quality_flags
from .run import BuildResult, Interrupted, Reporter
from .store import StoreError

app = typer.Typer(add_completion=False, no_args_is_help=True,
                  help="A make-like builder for dough-manipulation datasets. See README.md.")

EXIT_FAILED, EXIT_SPEC, EXIT_LOCKED, EXIT_CORRUPT, EXIT_INPUT, EXIT_INTERRUPTED = 1, 2, 3, 4, 5, 130
BAG_SUMMARY = "stages.lib.bagio:bag_summary"
PIPELINE_OPT = typer.Option(Path("pipeline.yaml"), "--pipeline", "-p", help="The pipeline file.")
STORE_OPT = typer.Option(None, "--store", help="The store: a folder or s3://BUCKET/PREFIX (default: pipeline.yaml's "
                         "`store:`). S3 credentials and endpoint come from the AWS variables and config files.")


def _near(name: str, names) -> str:
    import difflib

    close = difflib.get_close_matches(name, list(names), n=3)
    return f"; did you mean {', '.join(close)}?" if close else ""


def err(msg: str) -> None:
    typer.echo(msg, err=True)


def _guard(fn):
    """Turn known error families into messages and exit codes, never tracebacks."""
    import functools

    @functools.wraps(fn)
    def wrapper(*a, **k):
        try:
            return fn(*a, **k)
        except (SpecError, UsageError, StoreError, StoreNotWritable) as e:
            err(f"error: {e}")
            raise typer.Exit(EXIT_SPEC)
        except LockBusy as e:
            err(f"error: {e}")
            raise typer.Exit(EXIT_LOCKED)
        except Interrupted as e:
            err(f"interrupted: {e.result.committed} units committed this run; run the command again to "
                "continue from them")
            raise typer.Exit(EXIT_INTERRUPTED)
    return wrapper


# --- rendering ----------------------------------------------------------------------------

class RichReporter(Reporter):
    def __init__(self, totals: dict[str, int], enabled: bool = True):
        self.enabled = enabled and sum(totals.values()) > 0
        if not self.enabled:
            return
        from rich.console import Console
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

        self.progress = Progress(TextColumn("{task.description:<14}"), BarColumn(), MofNCompleteColumn(),
                                 TextColumn("[red]{task.fields[failed]} failed"), TimeElapsedColumn(),
                                 TextColumn("eta"), TimeRemainingColumn(), console=Console(stderr=True),
                                 transient=False)
        self.estimate = dict(totals)  # refined as each stage learns its real unit count
        self.overall = self.progress.add_task("all", total=sum(totals.values()), failed=0)
        self.tasks = {}
        self.queued_n: Counter = Counter()
        self.failed = Counter()
        self.progress.start()

    def queued(self, d):
        """A unit joins the run queue: its stage's bar appears, and grows past the plan's
        estimate when dynamic state partitions turn out more."""
        if not self.enabled:
            return
        self.queued_n[d.stage] += 1
        if d.stage not in self.tasks:
            self.tasks[d.stage] = self.progress.add_task(d.stage, total=max(self.estimate.get(d.stage, 0), 1), failed=0)
        if self.queued_n[d.stage] > self.estimate.get(d.stage, 0):
            self.estimate[d.stage] = self.queued_n[d.stage]
            self.progress.update(self.tasks[d.stage], total=self.estimate[d.stage])
            self.progress.update(self.overall, total=sum(self.estimate.values()))

    def unit_done(self, d, result):
        if not self.enabled:
            return
        bad = result.get("status") != "ok"
        self.failed[d.stage] += bad
        self.failed["all"] += bad
        self.progress.update(self.tasks[d.stage], advance=1, failed=self.failed[d.stage])
        self.progress.update(self.overall, advance=1, failed=self.failed["all"])

    def close(self):
        if self.enabled:
            self.progress.stop()


# --- commands -----------------------------------------------------------------------------

@app.command()
@_guard
def build(targets: Optional[list[str]] = typer.Argument(None, help="What to build: STAGE, STAGE/PARTITION "
                                                    "(a glob, e.g. mesh/s00_e001/3) or an episode glob; "
                                                    "default everything. Only they and what they read are planned."),
          pipeline: Path = PIPELINE_OPT,
          force: list[str] = typer.Option([], "--force", help="Rebuild this target even when fresh (repeatable): "
                                          "a new artifact beside the old, which the run cache keeps."),
          force_downstream: bool = typer.Option(False, "--force-downstream",
                                                help="With --force: also rebuild everything that reads it."),
          dry_run: bool = typer.Option(False, "--dry-run", "-n", help="Print the plan; run nothing."),
          json_out: bool = typer.Option(False, "--json", help="Machine-readable output on stdout."),
          jobs: int = typer.Option(1, "--jobs", "-j", help="Parallel units."),
          scheduler: str = typer.Option("processes", "--scheduler",
                                        help="threads | processes | local-cluster:N | tcp://HOST:PORT"),
          episodes: Optional[str] = typer.Option(None, "--episodes", help="Only episodes matching this glob."),
          set_: list[str] = typer.Option([], "--set", help="STAGE.PARAM=VALUE for this run (keyed like any change)."),
          no_wait: bool = typer.Option(False, "--no-wait", help="Fail at once if another build holds the store."),
          quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress bars, and no plan on stderr."),
          store: Optional[str] = STORE_OPT):
    """Build every stale (stage, partition) unit, and say why each one ran."""
    parse_scheduler(scheduler, jobs)  # a bad --scheduler or -j fails before any work
    if force_downstream and not force:
        raise UsageError("--force-downstream needs --force TARGET")
    proj = Project(pipeline, episodes, set_, store)
    wanted, forced = proj.targets(targets), proj.targets(force)
    if dry_run:
        planner = proj.planner()
        decisions = planner.plan()
        if wanted or forced:
            from .targets import closure

            decisions = closure(planner, decisions, (wanted or []) + (forced or []))
        if can_write(proj):  # a dry run may save its hashes, unless a build owns the store now
            proj.statcache.save()
        if json_out:
            typer.echo(json.dumps({"tasks": [{"stage": d.stage, "partition": d.partition, "status": d.status,
                                              "reason": {"kind": d.reason.kind, "detail": d.reason.detail}}
                                             for d in decisions if d.status != "fresh"],
                                   "fresh": sum(d.status == "fresh" for d in decisions)}))
        else:
            typer.echo(f"plan for {proj.pipeline.path}" + (f" ({', '.join(targets)})" if targets else "") + ":")
            typer.echo("\n".join(render_plan(decisions, proj.pipeline.order, _restorable(proj))))
            if forced:
                typer.echo(f"  forced: {', '.join(force)}" + (" and what reads it" if force_downstream else ""))
            if planner.skipped_dataset:
                typer.echo("  (dataset-level stages are skipped when --episodes is given)")
        return
    lease = proj.lease("build")
    lease.acquire(wait=not no_wait, say=err)
    try:
        res, cutoff = build_locked(proj, jobs, scheduler, show_plan=not json_out and not quiet,
                                   progress=not quiet and not json_out, make_reporter=RichReporter, say=err,
                                   targets=wanted, force=forced, force_downstream=force_downstream)
    finally:
        lease.release()
    _print_build(res, json_out, cutoff)
    if res.failed:
        raise typer.Exit(EXIT_FAILED)


def _restorable(proj):
    """Whether a stale unit's artifact is already in the store (the run cache restores it)."""
    keys: dict[str, set] = {}

    def check(d) -> bool:
        if d.stage not in keys:
            keys[d.stage] = proj.store.object_keys(d.stage)
        return d.key in keys[d.stage]
    return check


def _print_build(res: BuildResult, json_out: bool, cutoff: int) -> None:
    if json_out:
        typer.echo(json.dumps({**res.to_json(), "cut_off": cutoff}))
        return
    typer.echo(f"built {len(res.built)}, restored {len(res.restored)} from cache, {res.fresh} fresh, "
               f"{len(res.failed)} failed, {len(res.skipped)} skipped, {cutoff} cut off early "
               f"in {res.seconds:.1f} s")
    for d, e in res.failed[:20]:  # one line each; the whole story is in the unit's log
        first = (e or "").strip().splitlines()[0] if e else "?"
        first = first if len(first) <= 200 else first[:197] + "..."
        typer.echo(f"  FAILED {d.stage} {d.partition}: {first}  (doughbuild log {d.stage}/{d.partition})")
    if len(res.failed) > 20:
        typer.echo(f"  ... and {len(res.failed) - 20} more failed units (doughbuild status lists them)")
    by = Counter(d.reason.detail if d.reason else "" for d in res.skipped)
    for detail, n in by.most_common(5):
        typer.echo(f"  skipped {n}: {detail}")


GRID_ALL_ROWS = 60


@app.command()
@_guard
def status(targets: Optional[list[str]] = typer.Argument(None, help="Only these targets and what they read "
                                                     "(as `build` takes them)."),
           pipeline: Path = PIPELINE_OPT, json_out: bool = typer.Option(False, "--json"),
           episodes: Optional[str] = typer.Option(None, "--episodes"),
           show_all: bool = typer.Option(False, "--all", help="List every partition, not only those with work left "
                                         f"(the grid lists all anyway up to {GRID_ALL_ROWS} partitions)."),
           store: Optional[str] = STORE_OPT):
    """Stage × episode: fresh, stale, failed, missing or blocked (an upstream unit failed), with counts."""
    proj = Project(pipeline, episodes, store=store)
    decisions = proj.plan(proj.targets(targets))
    # One flat count over (row, stage, word), then folded: 10^5 nested-dict updates cost 0.3 s.
    counts = Counter((d.scope.episode or d.scope.session or d.scope.name, d.stage, status_word(d)) for d in decisions)
    cell: dict[str, dict[str, Counter]] = defaultdict(lambda: defaultdict(Counter))
    totals: dict[str, Counter] = defaultdict(Counter)
    for (row, stage, word), n in counts.items():
        cell[row][stage][word] = n
        totals[stage][word] += n
    order = proj.pipeline.order
    flags = quality_flags(proj.store)
    if json_out:
        typer.echo(json.dumps({"stages": {s: dict(totals[s]) for s in order},
                               "partitions": {r: {s: dict(c) for s, c in row.items()} for r, row in cell.items()},
                               "flags": flags}))
        return
    from rich.console import Console
    from rich.table import Table

    console = Console(width=max(100, 30 + 5 * len(order)))  # the grid needs its columns even in a pipe
    words = ("fresh", "stale", "failed", "missing", "blocked")
    colors = {"fresh": "green", "stale": "yellow", "failed": "red", "missing": "magenta", "blocked": "red"}
    marks = {"fresh": "✓", "stale": "~", "failed": "✗", "missing": "?", "blocked": "-"}
    t = Table(title=f"stages of {proj.pipeline.path}")
    t.add_column("#", justify="right")
    t.add_column("stage")
    t.add_column("level")
    for w in words:
        t.add_column(w, justify="right", style=colors[w])
    for i, s in enumerate(order, 1):
        t.add_row(str(i), s, proj.pipeline.spec.stages[s].partition, *[str(totals[s].get(w, "")) for w in words])
    console.print(t)
    # One compact row per partition: a mark per stage (its worst unit), numbered as above.
    g = Table(title="partitions (✓ fresh, ~ stale, ✗ failed, ? missing, - blocked; n = units not fresh)")
    g.add_column("partition", no_wrap=True)
    for i, _ in enumerate(order, 1):
        g.add_column(str(i), justify="center")
    # Past a screenful, only partitions with work left: 10,000 all-fresh rows hide the few that matter.
    rows = sorted(cell)
    if not show_all and len(rows) > GRID_ALL_ROWS:
        all_fresh = {r for r in rows if all(c.keys() == {"fresh"} for c in cell[r].values())}
        rows = [r for r in rows if r not in all_fresh]
        g.caption = f"{len(all_fresh)} of {len(cell)} partitions are all fresh and not listed (--all lists them)"
    for row in rows:
        vals = []
        for s in order:
            c = cell[row].get(s)
            if not c:
                vals.append("")
                continue
            worst = next(w for w in ("failed", "blocked", "missing", "stale", "fresh") if c.get(w))
            bad = sum(c.values()) - c.get("fresh", 0)
            vals.append(f"[{colors[worst]}]{marks[worst]}{bad if bad > 1 else ''}[/]")
        g.add_row(row, *vals)
    console.print(g)
    if flags:
        by_kind = Counter(f["kind"] for f in flags)
        console.print(f"[bold]{len(flags)} quality flags[/] ({', '.join(f'{k} {n}' for k, n in sorted(by_kind.items()))}):")
        for f in flags[:30]:
            console.print(f"  [yellow]{f['kind']:<12}[/] {f['target']:<16} {f['detail']}")
        if len(flags) > 30:
            console.print(f"  ... and {len(flags) - 30} more (--json lists all)")


@app.command()
@_guard
def why(targets: list[str] = typer.Argument(..., help="EPISODE\\[/STATE] \\[STAGE] as always, or targets as "
                                             "`build` takes them: STAGE, STAGE/PARTITION, an episode glob."),
        pipeline: Path = PIPELINE_OPT, json_out: bool = typer.Option(False, "--json"),
        set_: list[str] = typer.Option([], "--set", help="Explain as if these --set values were given."),
        store: Optional[str] = STORE_OPT):
    """Explain why each unit of the targets is fresh or would rebuild (an episode's units
    include its session's and the dataset's)."""
    proj = Project(pipeline, None, set_, store)
    stages = proj.pipeline.spec.stages
    if len(targets) == 2 and targets[1] in stages and targets[0] not in stages:  # EPISODE[/STATE] STAGE
        ep, _, state = targets[0].partition("/")
        targets = [f"{targets[1]}/{ep}" + (f"/{state}" if state else ""), f"{targets[1]}/{ep}/*"][: 1 if state else 2]
        if ep not in proj.parts.episodes:
            raise UsageError(f"no episode '{ep}' in {proj.pipeline.path}{_near(ep, proj.parts.episodes)}")
    wanted = proj.targets(targets)
    episodes = {t.pattern.split("/")[0] for t in wanted if t.stage is None}
    sessions = {proj.parts.session_of(e) for e in proj.parts.episodes if any(fnmatchcase(e, g) for g in episodes)}
    rows = []
    for d in proj.planner().plan():
        sc = d.scope
        mine = any(t.matches(d.stage, sc) or (t.stage is None and sc.state == "*" and t.could_hold(sc.episode))
                   for t in wanted)
        mine = mine or (episodes and ((sc.level == "session" and sc.session in sessions) or sc.level == "dataset"))
        if not mine:
            continue
        code = proj.pipeline.spec.stages[d.stage]
        rule = f"version {code.version!r}" if code.version else "module source + local imports"
        rows.append({"stage": d.stage, "partition": d.partition, "status": d.status, "key": d.key,
                     "code_rule": rule,
                     "reason": None if d.reason is None else {"kind": d.reason.kind, "detail": d.reason.detail}})
    if json_out:
        typer.echo(json.dumps(rows))
        return
    for r in rows:
        why_ = "fresh" if r["reason"] is None else f"{r['status']} — {r['reason']['kind']}: {r['reason']['detail']}"
        extra = f"  [code digest: {r['code_rule']}]" if r["reason"] and r["reason"]["kind"] == "code" else ""
        typer.echo(f"{r['stage']:<14} {r['partition']:<22} {why_}{extra}")


@app.command()
@_guard
def verify(pipeline: Path = PIPELINE_OPT, json_out: bool = typer.Option(False, "--json"),
           store: Optional[str] = STORE_OPT):
    """Re-hash every current artifact against its recorded digest. Corrupt ones rebuild next time."""
    proj = Project(pipeline, store=store)
    lease = proj.lease("verify")
    lease.acquire(wait=True, say=err)
    bad, checked = [], 0
    try:
        proj.store.reload()
        for (stage, part), ref in sorted(proj.store.refs.items()):
            if ref.status == "corrupt":  # found by an earlier verify and not rebuilt since: still corrupt
                checked += 1
                bad.append({"stage": stage, "partition": part, "key": ref.key, "problem": ref.error or "corrupt",
                            "earlier": True})
                continue
            if ref.status != "ok":
                continue
            checked += 1
            try:
                got = proj.store.rehash(stage, ref.key)
                problem = None if got == ref.digest else f"digest {got[:12]} != recorded {ref.digest[:12]}"
            except Exception as e:  # unreadable chunks are corruption too
                problem = f"unreadable: {type(e).__name__}: {e}"
            if problem:
                bad.append({"stage": stage, "partition": part, "key": ref.key, "problem": problem, "earlier": False})
                proj.store.commit_ref(ref.as_corrupt(problem))
    finally:
        lease.release()
    if json_out:
        typer.echo(json.dumps({"checked": checked, "corrupt": bad}))
    else:
        typer.echo(f"verified {checked} artifacts: {len(bad)} corrupt")
        for b in bad:
            when = " (found by an earlier verify)" if b["earlier"] else ""
            typer.echo(f"  CORRUPT {b['stage']} {b['partition']}: {b['problem']}{when}; rebuilds on the next build")
    if bad:
        raise typer.Exit(EXIT_CORRUPT)


@app.command()
@_guard
def gc(pipeline: Path = PIPELINE_OPT, dry_run: bool = typer.Option(False, "--dry-run", "-n"),
       keep_last: Optional[int] = typer.Option(None, "--keep-last", min=0, help="Keep the N newest unreferenced "
                                               "artifacts of each unit (what switching back restores at once)."),
       older_than: Optional[float] = typer.Option(None, "--older-than", min=0, help="Only remove unreferenced "
                                                  "artifacts made more than DAYS ago."),
       json_out: bool = typer.Option(False, "--json"),
       store: Optional[str] = STORE_OPT):
    """Delete artifacts no ref points at (the run cache), and staging leftovers.

    By default all of the run cache; --keep-last and --older-than keep part of it. On an object store,
    artifacts younger than the grace period (1 h) are kept: a concurrent build may still name them."""
    proj = Project(pipeline, store=store)
    lease = proj.lease("gc")
    lease.acquire(wait=True, say=err)
    if proj.remote:
        from .store_s3 import gc as s3_gc

        select = (lambda st, d: _cache_to_drop(st, d, keep_last, older_than)) \
            if keep_last is not None or older_than is not None else None
        try:
            out = s3_gc(proj.store, dry_run=dry_run, select=select)
        finally:
            lease.release()
        n = out.get("removed", out.get("would_remove", 0))
        if json_out:
            typer.echo(json.dumps(out))
        else:
            typer.echo(f"{'would remove' if dry_run else 'removed'} {n} unreferenced artifacts "
                       f"({out.get('bytes', 0) / 1e6:.1f} MB); kept {out.get('kept_young', 0)} younger than the grace period")
        return
    try:
        proj.store.reload()
        live = {(s, r.key) for (s, _), r in proj.store.refs.items()}
        dead = [(s, k) for s, k in proj.store.iter_objects() if (s, k) not in live]
        if keep_last is not None or older_than is not None:
            dead = _cache_to_drop(proj.store, dead, keep_last, older_than)
        size = sum(_du(proj.store.artifact_path(s, k)) for s, k in dead)
        if not dry_run:
            for s, k in dead:
                proj.store.remove_artifact(s, k)
            proj.store.clear_staging()
            proj.store.compact()
    finally:
        lease.release()
    if json_out:
        typer.echo(json.dumps({"removed" if not dry_run else "would_remove": len(dead), "bytes": size}))
    else:
        typer.echo(f"{'would remove' if dry_run else 'removed'} {len(dead)} unreferenced artifacts ({size / 1e6:.1f} MB)")


def _cache_to_drop(store, dead: list, keep_last: int | None, older_than: float | None) -> list:
    """The unreferenced artifacts to remove: past the N newest of their (stage, partition)
    (--keep-last) and made before the cut-off (--older-than); both when both are given."""
    made = {}
    for s, k in dead:
        try:
            prov = store.provenance(s, k).get("doughbuild", {})
        except Exception:  # unreadable: nothing worth keeping
            prov = {}
        made[(s, k)] = (prov.get("partition", "?"), float(prov.get("ended") or prov.get("started") or 0.0))
    drop = set(made)
    if older_than is not None:
        cut = time.time() - older_than * 86400
        drop &= {sk for sk, (_, t) in made.items() if t < cut}
    if keep_last is not None:
        by_unit: dict = defaultdict(list)
        for (s, k), (part, t) in made.items():
            by_unit[(s, part)].append((t, s, k))
        drop &= {(s, k) for items in by_unit.values() for _, s, k in sorted(items, reverse=True)[keep_last:]}
    return [sk for sk in dead if sk in drop]


def _du(p: Path) -> int:
    return sum(f.stat().st_size for f in p.rglob("*") if f.is_file())


@app.command()
@_guard
def log(targets: list[str] = typer.Argument(..., help="STAGE/PARTITION (globs allowed), STAGE or an episode."),
        pipeline: Path = PIPELINE_OPT,
        store: Optional[str] = STORE_OPT):
    """Print the log of each target unit's current build: what its stage printed, its
    warnings, and a failure's full traceback."""
    proj = Project(pipeline, store=store)
    wanted = proj.targets(targets)
    shown = 0
    for (stage, part), ref in sorted(proj.store.refs.items()):
        if ref.status == "removed" or not any(t.stage in (None, stage) and _target_partition(t, part)
                                              for t in wanted):
            continue
        shown += 1
        text = proj.store.get_log(stage, ref.key)
        head = f"== {stage} {part}: {ref.status}" + (f" ({ref.seconds:.2f} s)" if ref.seconds else "")
        typer.echo(head)
        typer.echo(text.rstrip() if text else ("(no output)" if ref.status == "ok" else ref.error or "(no log)"))
    if not shown:
        raise UsageError(f"no built unit matches {' '.join(targets)} (doughbuild status shows what is built)")


def _target_partition(t, part: str) -> bool:
    if t.stage is not None:
        return fnmatchcase(part, t.pattern)
    ep, _, state = t.pattern.partition("/")
    p_ep, _, p_state = part.partition("/")
    return fnmatchcase(p_ep, ep) and (not state or not p_state or fnmatchcase(p_state, state))


@app.command()
@_guard
def clean(targets: list[str] = typer.Argument(..., help="STAGE, STAGE/PARTITION or an episode glob."),
          pipeline: Path = PIPELINE_OPT, json_out: bool = typer.Option(False, "--json"),
          store: Optional[str] = STORE_OPT):
    """Remove the refs of the target units: the next build finds them missing (and what
    reads them stale). Their artifacts stay in the run cache until `gc`."""
    proj = Project(pipeline, store=store)
    wanted = proj.targets(targets)
    lease = proj.lease("clean")
    lease.acquire(wait=True, say=err)
    try:
        proj.store.reload()
        gone = [(s, p) for (s, p) in sorted(proj.store.refs) if any(t.stage in (None, s) and _target_partition(t, p)
                                                                    for t in wanted)]
        for s, p in gone:
            proj.store.remove_ref(s, p)
    finally:
        lease.release()
    if json_out:
        typer.echo(json.dumps({"cleaned": [f"{s}/{p}" for s, p in gone]}))
    else:
        typer.echo(f"cleaned {len(gone)} units (their artifacts stay until `doughbuild gc`)")


@app.command()
@_guard
def params(stage: str = typer.Argument(..., help="A stage of the pipeline."), pipeline: Path = PIPELINE_OPT,
           set_: list[str] = typer.Option([], "--set", help="Show as if these --set values were given."),
           json_out: bool = typer.Option(False, "--json")):
    """Each parameter of a stage: its default, its value in this pipeline, and where that
    comes from (default, pipeline.yaml, then each override, review and --set that changes it)."""
    from .plan import _flatten
    from .stageapi import describe

    proj = Project(pipeline, None, set_, sources=False)  # the recordings need not exist yet
    if stage not in proj.pipeline.spec.stages:
        raise UsageError(f"no stage '{stage}'{_near(stage, proj.pipeline.spec.stages)}")
    planner = proj.planner()
    info = planner.stages[stage]
    model = describe(info.fn_ref).params_model
    if model is None:
        raise UsageError(f"stage '{stage}' ({info.fn_ref}) takes no parameters")
    default = _flatten(model().model_dump(mode="json"))
    value = _flatten(info.validate(info.params))
    given = _flatten(info.params)
    rows = []
    for name in default:
        src = "pipeline.yaml" if name in given or any(k.startswith(name + ".") for k in given) else "default"
        changes = [{"match": m, "value": v, "from": label} for m, path, v, label in info.patches
                   if ".".join(path) == name or name.startswith(".".join(path) + ".")]
        rows.append({"param": name, "default": default[name], "value": value.get(name), "source": src,
                     "changed_by": changes, "description": _describe(model, name)})
    if json_out:
        typer.echo(json.dumps({"stage": stage, "function": info.fn_ref, "params": rows}, default=str))
        return
    typer.echo(f"{stage} ({info.fn_ref}); {proj.pipeline.path}")
    for r in rows:
        mark = "" if r["value"] == r["default"] else f"   (default {r['default']!r})"
        typer.echo(f"  {r['param']} = {r['value']!r}   [{r['source']}]{mark}")
        for c in r["changed_by"]:
            typer.echo(f"      {c['value']!r} where {c['match']}   [{c['from']}]")


def _describe(model, dotted: str) -> str:
    """The Field description of a (possibly nested) parameter."""
    for part in dotted.split("."):
        field = getattr(model, "model_fields", {}).get(part)
        if field is None:
            return ""
        model = field.annotation
    return field.description or ""


@app.command()
@_guard
def publish(pipeline: Path = PIPELINE_OPT, name: str = typer.Option("dough", "--name", help="Dataset name."),
            stage: str = typer.Option("publish", "--stage", help="The dataset-level stage to publish."),
            out: Optional[Path] = typer.Option(None, "--out", help="Default: artifacts/published next to the store "
                                               "(beside the pipeline when the store is on S3)."),
            to: Optional[str] = typer.Option(None, "--to", help="The dataset's own location instead of OUT/NAME: "
                                             "s3://BUCKET/PREFIX/NAME (or a folder)."),
            jobs: int = typer.Option(1, "--jobs", "-j"), scheduler: str = typer.Option("processes", "--scheduler"),
            json_out: bool = typer.Option(False, "--json"), quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress bars."),
            no_wait: bool = typer.Option(False, "--no-wait"),
            allow_partial: bool = typer.Option(False, "--allow-partial", help="Publish and move `latest` even "
                                               "when units the dataset depends on failed; their episodes are listed."),
            store: Optional[str] = STORE_OPT):
    """Bring the dataset stage up to date, then write artifacts/published/NAME/vN.zarr and move `latest`.

    With --to s3://BUCKET/PREFIX/NAME the versions and `latest` go there (vN.zarr complete
    before `latest` names it). While a unit the dataset depends on has failed, nothing is
    published and `latest` stays (exit 1), unless --allow-partial, or the failed episode or
    state is rejected in reviews.yaml. An unchanged dataset creates no version; one equal to
    an older version points `latest` back at it. Older versions stay until removed."""
    from .project import publish_blockers
    from .publish import check_destination, export, lineage

    parse_scheduler(scheduler, jobs)
    to = to if isinstance(to, str) else None  # a direct call (demo's) leaves typer's OptionInfo default
    if to is not None and out is not None:
        raise UsageError("--to names the dataset's location and --out the folder of datasets: give one")
    if to is not None and to.startswith("s3://"):
        check_destination(to.rstrip("/"))  # a missing bucket fails now, not after the build
    if stage not in load(pipeline).spec.stages:
        raise UsageError(f"no stage '{stage}' in {pipeline}")
    proj = Project(pipeline, store=store)
    lease = proj.lease("publish")
    lease.acquire(wait=not no_wait, say=err)
    path, outcome, blockers = None, "withheld", []
    try:
        res, _ = build_locked(proj, jobs, scheduler, show_plan=False, progress=not quiet and not json_out,
                              make_reporter=RichReporter, say=err)
        ref = proj.store.refs.get((stage, "all"))
        blockers = publish_blockers(proj, stage)
        if ref is not None and ref.status == "ok" and (allow_partial or not blockers):
            if to is not None:
                dest = to.rstrip("/") if to.startswith("s3://") else Path(to)
            else:
                dest = (out or proj.published_root()) / name
            from .cli_review import counted_bar

            with counted_bar(not quiet and not json_out, "export") as tick:
                path, outcome = export(proj.store, stage, ref.key, dest, lineage(proj.store, proj.pipeline, stage),
                                       ref.digest, progress=tick)
    finally:
        lease.release()
    left_out = sorted({b["of"] for b in blockers})
    info = {"path": str(path) if path else None, "created": outcome == "created", "outcome": outcome,
            "left_out": left_out, "failed_units": blockers, "build": res.to_json()}
    if json_out:
        typer.echo(json.dumps(info))
    else:
        _print_build(res, False, 0)
        for b in blockers[:10]:
            typer.echo(f"  failed: {b['stage']} {b['partition']}: {b['error']}")
        if len(blockers) > 10:
            typer.echo(f"  ... and {len(blockers) - 10} more failed units")
        if path is None and ref is not None and ref.status == "ok":
            typer.echo(f"not published: {len(blockers)} units the dataset depends on failed (leaving out "
                       f"{', '.join(left_out) or 'all'}); `latest` is unchanged. Fix them, reject them in "
                       "reviews.yaml (doughbuild review EPISODE reject), or publish with --allow-partial.")
        elif path is None:
            why = ref.error if ref is not None else "it was not built"
            typer.echo(f"not published: stage '{stage}' has no output: {why}")
        else:
            verb = {"created": "published", "unchanged": "unchanged, still", "reverted": "unchanged dataset: latest points back at"}
            typer.echo(f"{verb[outcome]} {path}" + (f" (left out: {', '.join(left_out)})" if left_out else ""))
    if res.failed or path is None or blockers:
        raise typer.Exit(EXIT_FAILED)


@app.command()
@_guard
def bag(file: Path = typer.Argument(..., help="A ROS1 .bag file or ROS2 bag folder."),
        json_out: bool = typer.Option(False, "--json")):
    """Topics, types, message counts and time range of a bag (to write the recording section)."""
    from .stage import StageError
    from .stageapi import import_function

    if not file.exists():
        raise UsageError(f"{file}: no such file or folder")
    bag_summary = import_function(BAG_SUMMARY)  # a stage helper: the engine knows stages only by reference
    try:
        info = bag_summary(file)
    except StageError as e:
        err(f"error: {e}")
        raise typer.Exit(EXIT_INPUT)
    if json_out:
        typer.echo(json.dumps(info, default=str))
        return
    for k, v in info.items():
        if k != "topics":
            typer.echo(f"{k}: {v}")
    for t in info.get("topics", []):
        typer.echo(f"  {t['topic']}  {', '.join(t.get('types', []))}  {t.get('messages', '?')} msgs  "
                   f"{t.get('connections', '?')} connection(s)")


@app.command()
@_guard
def simulate(outdir: Path = typer.Argument(..., help="Where recordings/, calibration/ and ground_truth/ go."),
             episodes: int = typer.Option(3, "--episodes"), sessions: int = typer.Option(1, "--sessions"),
             seed: int = typer.Option(0, "--seed"),
             resolution: Optional[str] = typer.Option(None, "--resolution", help="WxH, e.g. 320x240"),
             fps: Optional[float] = typer.Option(None, "--fps", help="Image rate (robot state is >= 100 Hz)."),
             json_out: bool = typer.Option(False, "--json"),
             force: bool = typer.Option(False, "--force", help="Replace recordings already in OUTDIR.")):
    """Simulate the 6-camera rig: real ROS1 bags of a robot squeezing dough, with ground truth.

    Refuses to write over recordings already in OUTDIR unless --force (which replaces them)."""
    _make_room(outdir, force)
    summary = _simulate(outdir, episodes, sessions, seed, resolution, fps, quiet=json_out)
    if json_out:
        typer.echo(json.dumps(summary, default=str))


SIMULATED = ("recordings", "calibration", "ground_truth")


def _make_room(outdir: Path, force: bool) -> None:
    """Never write over recordings unasked: with --force, remove what a simulation writes."""
    import shutil

    there = [outdir / d for d in SIMULATED if (outdir / d).exists()]
    if there and not force:
        raise UsageError(f"{outdir} already holds recordings ({', '.join(d.name for d in there)}); "
                         "pass --force to replace them, or choose another folder")
    for d in there:
        shutil.rmtree(d)


def _simulate(outdir, episodes, sessions, seed, resolution, fps, quiet=False) -> dict:
    import doughrig as rig

    kw = {}
    if resolution:
        try:
            w, h = (int(x) for x in resolution.lower().split("x"))
        except ValueError:
            raise UsageError(f"--resolution '{resolution}': expected WxH, e.g. 320x240")
        kw["resolution"] = (w, h)
    if fps:
        kw["fps"] = fps
    from .cli_review import progress_bar

    t = time.time()
    # one tick per recording: each session's calibration-block take and each episode
    with progress_bar(not quiet, sessions * (episodes + 1), "simulate") as tick:
        summary = rig.simulate(Path(outdir), episodes=episodes, sessions=sessions, seed=seed, progress=tick, **kw)
    if not quiet:
        err(f"simulated {episodes * sessions} episodes in {time.time() - t:.1f} s into {outdir}")
    return summary


@app.command()
@_guard
def demo(dir: Path = typer.Argument(Path("demo"), help="Demo folder (default ./demo)."),
         episodes: int = typer.Option(3, "--episodes"), jobs: int = typer.Option(2, "--jobs", "-j"),
         seed: int = typer.Option(0, "--seed"), resolution: Optional[str] = typer.Option(None, "--resolution"),
         fps: Optional[float] = typer.Option(None, "--fps"),
         force: bool = typer.Option(False, "--force", help="Simulate afresh over DIR's recordings, and replace "
                                    "a DIR/pipeline.yaml that differs from the demo's.")):
    """Simulate recordings into DIR, write DIR/pipeline.yaml, build every stage and publish.

    Run again, it reuses DIR's recordings and store (only what changed rebuilds). It never
    writes over an edited DIR/pipeline.yaml or existing recordings unless --force."""
    import shutil

    template = Path(__file__).with_name("demo.yaml")  # package data: a copy of the repo's pipeline.yaml
    target = dir / "pipeline.yaml"
    if target.exists() and target.read_bytes() != template.read_bytes() and not force:
        raise UsageError(f"{target} exists and differs from the demo's pipeline; pass --force to replace it, "
                         f"or build it as it is with `doughbuild publish -p {target}`")
    dir.mkdir(parents=True, exist_ok=True)
    if force or not (dir / "recordings").exists():
        _make_room(dir, force)
        _simulate(dir, episodes, 1, seed, resolution, fps)
    else:
        err(f"{dir}/recordings exists: reusing it (--force simulates afresh)")
    shutil.copyfile(template, target)
    try:
        publish(pipeline=dir / "pipeline.yaml", name="dough", stage="publish", out=None, jobs=jobs,
                scheduler="processes", json_out=False, quiet=False, no_wait=False, allow_partial=False, store=None)
    finally:
        p = dir / "pipeline.yaml"
        typer.echo(f"next: doughbuild status -p {p} | doughbuild report -p {p} --out {dir / 'report'} | "
                   f"doughbuild inspect {sorted(discover(load(p)).episodes)[0]} -p {p} --out {dir / 'inspect'}")


@app.command()
@_guard
def schema(pipeline: Path = PIPELINE_OPT):
    """Print the JSON Schema of pipeline.yaml (for editor completion), with each stage's
    parameter model when the pipeline file is found."""
    from .schema import json_schema

    typer.echo(json.dumps(json_schema(load(pipeline) if pipeline.exists() else None), indent=2))


from . import cli_review  # noqa: E402,F401  (registers inspect, report and review on `app`)


def main():
    import sys

    if "COLUMNS" not in os.environ and not sys.stdout.isatty():  # a pipe or CI: help at a readable width
        os.environ["COLUMNS"] = "100"
    try:
        app()
    except SystemExit as e:  # typer ends every command so, with its exit code
        if e.code is None or isinstance(e.code, int):
            exit_now(e.code or 0)
        raise
    exit_now(0)


def exit_now(code: int) -> None:
    """End the command without the interpreter's teardown, once everything is written: the
    exit hooks run (multiprocessing's, dask's, logging's), the output is flushed, then the
    process ends. The teardown frees every object of every module one by one: after the
    demo's build 0.02-0.05 s (more with distributed loaded). Every write a command makes is
    complete before it returns (the store's writes are synchronous, its lock released), so
    nothing is lost: what is skipped is freeing memory the OS takes back anyway."""
    import atexit
    import sys

    atexit._run_exitfuncs()
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):  # a closed pipe: nothing more can reach the reader
            pass
    os._exit(code)


if __name__ == "__main__":  # python -m doughbuild.cli: run the imported module's app, where cli_review registered
    from doughbuild.cli import main as registered_main

    registered_main()
