"""A loaded project: the pipeline, its store, partitions and planner, and the build run
under the store's lease. The CLI is a thin layer over this module; scripts may use it too."""

from __future__ import annotations

import time
from collections import Counter
from pathlib import Path

from .config import UsageError, load
from .keys import StatCache
from .lock import Lease, LockBusy
from .noop import Stamp
from .partitions import Partitions, discover
from .plan import Planner, render_plan
from .executors import Starting, make_executor, start_forkserver, starts_slowly
from .run import BuildResult, Interrupted, Reporter, build as run_build
from .store import Store


class Project:
    """A loaded pipeline with its store, partitions and a planner."""

    def __init__(self, pipeline_path: Path, episodes: str | None = None, sets: list[str] | None = None,
                 store: str | None = None, sources: bool = True):
        """sources=False: the pipeline alone, for `params`: no recordings are looked for and
        no store is opened or created (an empty one in memory stands in)."""
        if store is not None and not isinstance(store, str):  # e.g. a typer default passed on by a caller
            raise TypeError(f"store must be a path or URL string, got {type(store).__name__}")
        self.pipeline = load(pipeline_path)
        self.store = Store(store or self.pipeline.store_path) if sources else Store.memory()
        self.parts = discover(self.pipeline, episodes) if sources else Partitions({}, {})
        if self.parts.objects:  # sources on object storage: their digests are their listing's (sources_s3)
            from .sources_s3 import ObjectStatCache

            self.statcache: StatCache = ObjectStatCache(self.statcache_path(), self.parts.objects)
        else:
            self.statcache = StatCache(self.statcache_path())
        self._lease = None
        self.before_import = None  # Planner.before_import of the planners made from here on
        self.sets = sets or []
        self.extra = review_overrides(self.pipeline)

    def targets(self, texts: list[str] | None):
        """Parse target strings (targets.py) against this project; None when there are none."""
        from .targets import parse

        return parse(texts, self.pipeline, self.parts.episodes) if texts else None

    def plan(self, targets=None, force=None, planner: Planner | None = None) -> list:
        """The plan, or the part of it the targets (and forced units) need."""
        from .targets import closure

        planner = planner or self.planner()
        decisions = planner.plan()
        wanted = list(targets or []) + list(force or [])
        return closure(planner, decisions, wanted) if wanted else decisions

    def planner(self) -> Planner:
        cls = Planner
        if self.parts.objects:
            from .sources_s3 import object_planner

            cls = object_planner(Planner)
        return cls(self.pipeline, self.store, self.parts, self.sets, self.extra, self.statcache,
                   before_import=self.before_import)

    def stage_modules(self, stages) -> list[str]:
        specs = self.pipeline.spec.stages
        return list(dict.fromkeys(specs[s].function.split(":", 1)[0] for s in stages if s in specs))

    def executor(self, scheduler: str, jobs: int, stages=(), forkserver: dict | None = None):
        """The executor units run on: objects among the sources are fetched into each worker's
        cache first (sources_s3), and under an S3 lease a lost lease stops the build at once.
        `stages`: those the build will run, whose modules a local cluster's workers start with;
        `forkserver`: what executors.start_forkserver returned for them."""
        ex = make_executor(scheduler, jobs, self.stage_modules(stages), forkserver)
        if self.parts.objects:
            from .sources_s3 import ObjectSourcesExecutor

            ex = ObjectSourcesExecutor(ex, self.parts.objects)
        if self._lease is not None and hasattr(self._lease, "lost"):
            from .store_s3 import LeaseWatch

            ex = LeaseWatch(ex, self._lease)
        return ex

    @property
    def remote(self) -> bool:
        """The store is not a local folder (an object store): its lease and gc differ."""
        return isinstance(self.store.root, str)

    def statcache_path(self) -> Path | None:
        """The stat cache describes this machine's files: beside a local store, and for an object
        store in the pipeline's folder, one per store URL."""
        root = self.store.root
        if not isinstance(root, str):
            return root / "statcache.json"
        if root.startswith("memory://"):
            return None
        from .keys import digest_text

        folder = self.pipeline.root / "artifacts"
        folder.mkdir(parents=True, exist_ok=True)
        return folder / f"statcache-{digest_text(root)[:12]}.json"

    def lease(self, command: str):
        root = self.store.root
        if isinstance(root, str) and root.startswith("s3://"):
            from .store_s3 import S3Lease, fence_commits  # a conditional put with an expiry: one holder across machines

            self._lease = S3Lease(root, command)
            fence_commits(self.store, self._lease)  # no ref is committed once the lease is lost
            return self._lease
        if isinstance(root, str):
            raise UsageError(f"store {root} lives in one Python process: open it with doughbuild.project, not the CLI")
        return Lease(root, command)

    def published_root(self) -> Path:
        """Where `publish` writes by default: next to a local store, else the pipeline's artifacts/."""
        return (self.pipeline.root / "artifacts" if self.remote else self.store.root.parent) / "published"


def review_overrides(pipeline) -> list:
    from .review import overrides

    return overrides(pipeline)


def build_locked(proj: Project, jobs: int, scheduler: str, show_plan: bool, progress: bool,
                 make_reporter=None, say=print, targets=None, force=None, force_downstream: bool = False):
    """Plan, then build what is stale (of `targets` and what they read, if given; `force`d
    units even when fresh); the caller holds the lease. (result, early cutoffs)."""
    proj.store.reload_if_changed()  # another build may have committed while we waited
    proj.store.clear_staging()  # leftovers of a killed build; nothing references them
    started = time.time()
    # A cluster takes seconds to start. When the plan must import stage code that is new to
    # this store (a cold store, a changed stage), there is almost surely work, so the cluster
    # starts then, beside those imports; a no-op plan imports nothing and starts nothing.
    starting: list[Starting] = []
    if starts_slowly(scheduler, jobs):
        def start(stages):
            # a local cluster's forkserver first: its imports run beside ours of distributed
            server = start_forkserver(scheduler, jobs, proj.stage_modules(stages))
            starting.append(Starting(lambda: proj.executor(scheduler, jobs, stages, server)))
        proj.before_import = start
    try:
        planner = proj.planner()
        with proj.statcache.one_pass():
            # A whole build whose every input is as it was when a plan last found all fresh
            # is a no-op without reading the refs or deciding a unit (noop.py).
            stamp = Stamp.of(planner) if not targets and not force else None
            known = stamp.fresh() if stamp is not None else None
            initial = [] if known is not None else proj.plan(targets, force, planner)
    except BaseException:
        for s in starting:
            s.discard()
        raise
    finally:
        proj.before_import = None
    totals: Counter = Counter()
    fresh, blocked, waited = [], [], set()
    for d in initial:  # one pass over what may be 10^5 decisions
        if d.status == "fresh":
            fresh.append(d)
        elif d.status == "blocked":
            blocked.append(d)
        elif d.status in ("stale", "pending"):
            totals[d.stage] += 1
            if d.status == "pending" and d.scope.state != "*":  # may be cut off early
                waited.add((d.stage, d.partition))
    if force:  # forced units run although the plan calls them fresh
        totals.update(d.stage for d in fresh if any(t.matches(d.stage, d.scope) for t in force))
    fresh_known = sum(known.values()) if known is not None else 0
    if known is None and stamp is not None and initial and len(fresh) == len(initial):
        stamp.keep(Counter(d.stage for d in initial))
    if show_plan:
        say("\n".join(render_plan(initial, proj.pipeline.order, fresh=fresh_known)))
    if not totals:  # nothing stale: the plan already is the result
        for s in starting:
            s.discard()
        res = BuildResult(fresh=len(fresh) + fresh_known, skipped=blocked, seconds=time.time() - started,
                          stamped=known is not None)
    else:
        executor = starting[0].get() if starting else proj.executor(scheduler, jobs, list(totals))
        interrupted = False
        reporter = Reporter()
        try:
            if progress and make_reporter:
                reporter = make_reporter(dict(totals))
            res = run_build(proj.planner(), executor, reporter, targets, force, force_downstream)
        except (Interrupted, LockBusy):  # Ctrl-C, or the S3 lease was lost (store_s3.LeaseLost)
            interrupted = True
            raise
        finally:
            executor.close(now=interrupted)
            reporter.close()
            proj.store.clear_staging()  # what workers that died mid-write left (live writers' dirs are spared)
            proj.statcache.save()
    proj.statcache.save()
    # Early cutoff: units that waited on an upstream rebuild and then turned out fresh.
    touched = {(d.stage, d.partition) for d in res.built + res.restored + res.skipped} | \
        {(d.stage, d.partition) for d, _ in res.failed}
    return res, len(waited - touched)


def can_write(proj) -> bool:
    """Nobody holds the store's lease (a dry run may then save its hashes)."""
    if proj.remote:
        return proj.lease("dry-run").holder() is None
    return not (proj.store.root / "lock.json").exists()


def quality_flags(store: Store) -> list[dict]:
    """Flags raised by current artifacts (e.g. the qa stage); only flagged ones are opened."""
    out = []
    flagged = sorted((sp, ref) for sp, ref in store.refs.items() if ref.status == "ok" and ref.flags)
    for (stage, part), ref in flagged:  # sort the few flagged, not all 10^5 refs
        for f in store.provenance(stage, ref.key).get("metrics", {}).get("flags", []):
            out.append({"stage": stage, "partition": part, **f})
    return out


def upstream(pipeline, stage: str) -> set[str]:
    """Every stage that `stage` reads, directly or not."""
    seen: set[str] = set()
    todo = list(pipeline.deps[stage])
    while todo:
        st = todo.pop()
        if st not in seen:
            seen.add(st)
            todo.extend(pipeline.deps[st])
    return seen


def publish_blockers(proj: Project, stage: str) -> list[dict]:
    """{stage, partition, of, error} for each failed unit the dataset stage depends on, except
    those a review rejected (reviews.yaml: the episode or state is left out on purpose);
    `of` is the episode (or session) it takes out of the dataset. Blocked units below a
    failure are not listed: the failure is their cause."""
    decisions = proj.planner().plan()
    wanted = upstream(proj.pipeline, stage)
    rejected = next((d.params or {} for d in decisions if d.stage == stage), {}).get("rejected", {})
    out = []
    for d in decisions:
        if d.stage not in wanted or d.reason is None or d.reason.kind != "failed":
            continue
        ep, state = d.scope.episode, d.scope.state
        if ep is not None and (ep in rejected or (state is not None and f"{ep}/{state}" in rejected)):
            continue
        ref = proj.store.refs.get((d.stage, d.partition))
        out.append({"stage": d.stage, "partition": d.partition, "of": ep or d.scope.session or d.partition,
                    "error": ref.error if ref is not None and ref.error else d.reason.detail})
    return out
