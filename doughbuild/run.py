"""The runner: a ready queue over the unit DAG, on an executor (executors.py).

Each (stage, partition) unit is decided the moment the units it reads are final (fresh,
committed, failed or skipped): its key holds their output digests, so it cannot be decided
sooner, and it need not wait for anything else (no waves). State partitions appear as their
episode's `states_from` unit commits, so episode 2's ingest runs while episode 1 meshes.
Stale units queue by the longest path below them, weighted by each stage's measured
seconds (HLFET list scheduling): what the tail waits on starts first.

Workers load their inputs from the store, call the stage function, and write the artifact
themselves (staging + rename); only a small result record comes back, and the client
appends the ref as each unit finishes, so a killed build keeps every finished unit. One
unit's failure is recorded with its message; units that read it are skipped; everything
else builds.
"""

from __future__ import annotations

import heapq
import io
import os
import sys
import threading
import time
import traceback
import warnings
from collections import OrderedDict, defaultdict, deque
from dataclasses import dataclass, field

from .executors import Executor
from .keys import combine, seed_from
from .plan import Decision, Planner, Reason, Scope
from .stageapi import add_pythonpath, describe
from .store import Ref, Store


# --- the task, as a worker sees it --------------------------------------------------------

def make_task(planner: Planner, d: Decision, pythonpath: list[str] | None = None) -> dict:
    info = planner.stages[d.stage]
    return {"stage": d.stage, "partition": d.partition, "key": d.key, "function": info.fn_ref,
            "params": d.params, "loads": d.loads, "scope": d.scope.as_dict(), "store": str(planner.store.root),
            "seed": seed_from(d.partition, d.inputs),
            "pythonpath": worker_pythonpath() if pythonpath is None else pythonpath,
            "provenance": {"stage": d.stage, "partition": d.partition, "key": d.key, "params": d.params,
                           "code_digest": d.code, "input_digests": d.inputs,
                           "input_keys": {a: v.keys() for a, v in d.loads.items()},
                           "overrides": d.overrides}}


def worker_pythonpath() -> list[str]:
    """The folders a worker puts on its sys.path to import the stages as the client does."""
    return [p for p in sys.path if p and os.path.isdir(p)][:16]


def execute(task: dict) -> dict:
    """Run one unit. Never raises for a stage failure: the failure is the result. What the
    stage prints, its warnings and a failure's traceback are kept as the unit's log."""
    t0 = time.time()
    out = {"stage": task["stage"], "partition": task["partition"], "key": task["key"]}
    buf = _capture_start()
    store = None
    failure = None
    try:
        add_pythonpath(reversed(task["pythonpath"]))
        store = _store(task["store"])
        desc = describe(task["function"])
        kwargs, excluded = {}, {}
        for arg, load in task["loads"].items():
            if load.kind == "files":
                kwargs[arg] = list(load.files)
            elif load.kind == "artifact":
                (stage, key), = load.artifacts.values()
                kwargs[arg] = _read(store, stage, key, load.view)
            else:
                kwargs[arg] = {n: _read(store, s, k, load.view) for n, (s, k) in load.artifacts.items()}
                excluded[arg] = dict(load.excluded)
        if desc.params_model is not None:
            kwargs["params"] = desc.params_model.model_validate(task["params"])
        if desc.wants_partition:
            kwargs["partition"] = dict(task["scope"])
        if desc.wants_seed:
            kwargs["seed"] = task["seed"]
        if desc.wants_excluded:
            kwargs["excluded"] = excluded
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")  # every unit's log shows its own warnings, not just the first's
            try:
                result = desc.func(**kwargs)
            finally:
                for w in caught:
                    buf.write(warnings.formatwarning(w.message, w.category, w.filename, w.lineno, w.line))
        t1 = time.time()
        attrs = result.get("attrs", {}) if isinstance(result, dict) else {}
        parts = attrs.get("partitions") if isinstance(attrs, dict) else None
        prov = dict(task["provenance"], started=t0, ended=t1, seconds=round(t1 - t0, 6))
        digest, views = store.write(task["stage"], task["key"], result, prov)
        flags = attrs.get("flags") if isinstance(attrs, dict) else None
        out.update(status="ok", digest=digest, views=views, seconds=time.time() - t0,
                   partitions=[str(p) for p in parts] if parts is not None else None,
                   flags=len(flags) if isinstance(flags, list) else None)
    except KeyboardInterrupt:
        raise
    except BaseException as e:  # a stage may fail in any way; the build goes on
        failure = "".join(traceback.format_exception(e))
        out.update(status="failed", error=format_error(e), seconds=time.time() - t0)
    finally:
        printed = _capture_stop(buf)
    if store is not None and (printed or failure):
        try:
            store.put_log(task["stage"], task["key"], _log_text(task, printed, failure))
        except Exception:  # a log that cannot be written must not turn a good unit into a failed one
            pass
    return out


def execute_batch(task: dict) -> list[dict]:
    """Several short units in one round trip to a worker (the runner batches units that are
    expected to take milliseconds): their results, in order."""
    return [execute(t) for t in task["batch"]]


LOG_LIMIT = 1 << 20  # a unit's log keeps its first and last half MB


def _log_text(task: dict, printed: str, failure: str | None) -> str:
    if len(printed) > LOG_LIMIT:
        printed = printed[: LOG_LIMIT // 2] + f"\n[... {len(printed) - LOG_LIMIT} characters left out ...]\n" + \
            printed[-LOG_LIMIT // 2:]
    parts = [f"{task['stage']} {task['partition']} (key {task['key']})\n"]
    if printed:
        parts.append("--- output and warnings ---\n" + printed + ("" if printed.endswith("\n") else "\n"))
    if failure:
        parts.append("--- failure ---\n" + failure)
    return "".join(parts)


# Stage output is captured per thread: sys.stdout and sys.stderr become proxies that write to
# the running unit's buffer (a thread pool runs several at once) or, outside a unit, through.
_UNIT = threading.local()


class _ThreadStream:
    def __init__(self, through):
        self.through = through

    def write(self, s: str) -> int:
        buf = getattr(_UNIT, "buf", None)
        return (buf if buf is not None else self.through).write(s)

    def flush(self) -> None:
        if getattr(_UNIT, "buf", None) is None:
            self.through.flush()

    def __getattr__(self, name):
        return getattr(self.through, name)


def _capture_start() -> io.StringIO:
    for name in ("stdout", "stderr"):
        if not isinstance(getattr(sys, name), _ThreadStream):
            setattr(sys, name, _ThreadStream(getattr(sys, name)))
    _UNIT.buf = io.StringIO()
    return _UNIT.buf


def _capture_stop(buf: io.StringIO) -> str:
    _UNIT.buf = None
    return buf.getvalue()


# Per worker process: the store opened once, and the last artifacts read (immutable under
# their key), so units that share an input (fps_shell and fps_mesh read one cloud) read it once.
_STORES: dict[str, Store] = {}
_READ: OrderedDict = OrderedDict()
_READ_BYTES = 0
READ_CACHE_BYTES = 256 << 20


def _store(root: str) -> Store:
    st = _STORES.get(root)
    if st is None:
        st = _STORES[root] = Store(root, create=False, load_logs=False)
    return st


def _read(store: Store, stage: str, key: str, view: str) -> dict:
    """One input as the stage sees it: the whole artifact, its attrs only, or its arrays only
    (with empty attrs, so a stage may still ask for them). Arrays come read-only: they may be
    shared with the next unit that reads the same artifact."""
    if view == "attrs":
        return {"attrs": dict(store.provenance(stage, key).get("metrics", {}))}
    global _READ_BYTES
    cache_key = (str(store.root), stage, key)
    art = _READ.get(cache_key)
    if art is None:
        import numpy as np

        art = store.read_artifact(stage, key)
        for a in art.values():
            if isinstance(a, np.ndarray):
                a.flags.writeable = False
        _READ[cache_key] = art
        _READ_BYTES += _nbytes(art)
        while len(_READ) > 1 and _READ_BYTES > READ_CACHE_BYTES:
            _READ_BYTES -= _nbytes(_READ.popitem(last=False)[1])
    else:
        _READ.move_to_end(cache_key)
    out = dict(art)
    out["attrs"] = {} if view == "arrays" else dict(art.get("attrs", {}))
    return out


def _nbytes(art: dict) -> int:
    return sum(getattr(a, "nbytes", 0) for a in art.values())


def format_error(e: BaseException) -> str:
    from .stage import StageError
    from .store import StoreError

    if isinstance(e, StageError):
        return str(e)
    if isinstance(e, StoreError):
        return f"store: {e}"
    tb = traceback.extract_tb(e.__traceback__)
    where = f" (at {os.path.basename(tb[-1].filename)}:{tb[-1].lineno} in {tb[-1].name})" if tb else ""
    return f"{type(e).__name__}: {e}{where}"


# --- the build loop -----------------------------------------------------------------------

DEPTH = 4             # at most this many times an executor's slots in flight ...
SHORT_WORK_S = 0.05   # ... while their expected seconds stay under this per slot
# Units expected to take less go to a worker together, this many seconds' worth, and at most
# BATCH_UNITS of them. A dask task costs ~5 ms of CPU across client, scheduler and worker, a
# pool call ~1 ms; on the demo at 2 cores, 0.2 s (105 dask tasks for 194 units, 180 at 0.02)
# made local-cluster:2 builds 6 % faster and -j 2 builds 3 % faster, 0.5 s no faster
# (benchmarks/scale.py). A batch commits when its last unit ends: at most 0.2 s late.
BATCH_S = 0.2
BATCH_UNITS = 32
# Workers that died this many times in a row, no unit ending in between, die of something
# no unit causes (a broken environment): the units left fail without a pool started for each.
LOST_IN_A_ROW = 10

@dataclass
class BuildResult:
    built: list[Decision] = field(default_factory=list)
    restored: list[Decision] = field(default_factory=list)
    failed: list[tuple[Decision, str]] = field(default_factory=list)
    skipped: list[Decision] = field(default_factory=list)
    fresh: int = 0
    seconds: float = 0.0
    unit_seconds: float = 0.0   # the units' own time, summed: over seconds × workers, how full the slots were
    stamped: bool = False       # a no-op answered by the no-op stamp (noop.py), without a plan

    @property
    def committed(self) -> int:
        return len(self.built) + len(self.restored) + len(self.failed)

    def to_json(self) -> dict:
        return {"built": len(self.built), "restored": len(self.restored), "failed": len(self.failed),
                "skipped": len(self.skipped), "fresh": self.fresh, "seconds": round(self.seconds, 3),
                "unit_seconds": round(self.unit_seconds, 3), "stamped": self.stamped,
                "failures": [{"stage": d.stage, "partition": d.partition, "error": err} for d, err in self.failed]}


class Interrupted(Exception):
    """Ctrl-C: the units committed so far are kept (`result`); a rerun continues from them."""

    def __init__(self, result: BuildResult):
        super().__init__("interrupted")
        self.result = result


class Reporter:
    """What the runner tells the outside world; the CLI renders it with rich."""

    def queued(self, d: Decision) -> None: ...
    def unit_done(self, d: Decision, result: dict) -> None: ...
    def close(self) -> None: ...


def build(planner: Planner, executor: Executor, reporter: Reporter | None = None, targets=None, force=None,
          force_downstream: bool = False) -> BuildResult:
    """Decide and run every unit (module docstring), or only `targets` (targets.Target) and
    what they read. `force`: targets rebuilt even when fresh, under a new key beside the old
    artifact (the run cache keeps it); `force_downstream`: also every unit that reads them.
    Ctrl-C raises Interrupted."""
    return _Build(planner, executor, reporter or Reporter(), targets, force or [], force_downstream).run()


class _Build:
    """The ready queue. Events: ("u", stage, partition) a unit is final; ("g", stage, episode)
    every unit of a state-level stage in one episode is final (what a fan-in waits for)."""

    def __init__(self, planner: Planner, executor: Executor, reporter: Reporter, targets=None, force=(),
                 force_downstream: bool = False):
        self.p, self.ex, self.rep = planner, executor, reporter
        # Targets: only wanted units are decided; wanting a unit wants every unit it reads.
        # --force marks units inside what is built (everything, unless targets narrow it).
        self.targets = list(targets) + list(force) if targets else None
        self.wanted: set | None = set() if self.targets is not None else None
        self.want_later: set[tuple[str, str]] = set()           # wanted before they exist
        self.wanted_groups: set[tuple[str, str]] = set()
        self.group_units: dict[tuple[str, str], list] = defaultdict(list)
        self.force, self.force_downstream = list(force), force_downstream
        self.forced: set[tuple[str, str]] = set()
        self.store = planner.store
        self.res = BuildResult()
        self.final: set[tuple[str, str]] = set()
        self.group_left: dict[tuple[str, str], int] = {}
        self.waiting: dict[tuple, list] = defaultdict(list)     # event -> units or expansions
        self.left: dict[tuple[str, str], int] = {}              # unit -> events it still waits for
        self.scopes: dict[tuple[str, str], Scope] = {}
        self.decide_next: deque = deque()
        self.runq: list = []                                    # (-priority, seq, decision)
        self.seq = 0
        self.priority, self.mean_s = _priorities(planner)
        self.ran: dict[str, list[float]] = defaultdict(lambda: [0.0, 0])   # stage -> [seconds, units] this build
        self.inflight_s = 0.0                                    # the expected seconds of what is in flight
        self.pythonpath = worker_pythonpath()
        self.lost: dict[tuple[str, str], int] = {}              # unit -> times its worker died under it
        self.lost_in_a_row = 0
        self.lost_error = ""                                     # set once LOST_IN_A_ROW is reached

    # --- the unit DAG, as it becomes known ---------------------------------------------
    def seed(self) -> None:
        if self.targets is not None:  # the episodes whose states a target may name: discover them
            for stage in self.p.p.order:
                if self.p.stages[stage].level == "state":
                    for e in self.p.parts.episodes:
                        if any(t.stage in (None, stage) and t.could_hold(e) for t in self.targets):
                            self.want_expansion(stage, e)
        for stage in self.p.p.order:
            info = self.p.stages[stage]
            if info.level != "state":
                for sc in self.p.scopes(stage)[0]:
                    self.add_unit(stage, sc)
                continue
            sf = self.p.p.spec.stages[stage].states_from
            for e in self.p.parts.episodes:
                if sf.startswith("source.") or (sf, e) in self.final:
                    self.expand(stage, e)
                else:
                    self.waiting[("u", sf, e)].append(("expand", stage, e))

    def expand(self, stage: str, episode: str) -> None:
        states, placeholder = self.p.episode_states(stage, episode)
        if placeholder is not None:  # its states_from unit failed there
            self.p.decided[(stage, placeholder.partition)] = placeholder
            self.res.skipped.append(placeholder)
        self.group_left[(stage, episode)] = len(states)
        for sc in states:
            self.group_units[(stage, episode)].append((stage, sc.name))
            self.add_unit(stage, sc)
        if not states:
            self.fire(("g", stage, episode))

    def add_unit(self, stage: str, sc: Scope) -> None:
        unit = (stage, sc.name)
        self.scopes[unit] = sc
        n = 0
        for ev in self.p.unit_deps(stage, sc):
            if not self.happened(ev):
                self.waiting[ev].append(("unit", stage, sc.name))
                n += 1
        self.left[unit] = n
        if self.wanted is None:
            if n == 0:
                self.decide_next.append(unit)
        elif unit in self.want_later or (stage, sc.episode) in self.wanted_groups or \
                any(t.matches(stage, sc) for t in self.targets):
            self.want(unit)

    # --- targets: wanting a unit wants what it reads -------------------------------------
    def want(self, unit: tuple[str, str]) -> None:
        if self.wanted is None or unit in self.wanted:
            return
        self.wanted.add(unit)
        for ev in self.p.unit_deps(unit[0], self.scopes[unit]):
            self.want_event(ev)
        if self.left[unit] == 0:
            self.decide_next.append(unit)

    def want_event(self, ev: tuple) -> None:
        kind, stage, name = ev
        if kind == "u":
            if (stage, name) in self.scopes:
                self.want((stage, name))
            else:
                self.want_later.add((stage, name))
                if self.p.stages[stage].level == "state":
                    self.want_expansion(stage, name.split("/", 1)[0])
        elif (stage, name) not in self.wanted_groups:
            self.wanted_groups.add((stage, name))
            for unit in self.group_units.get((stage, name), ()):
                self.want(unit)
            self.want_expansion(stage, name)

    def want_expansion(self, stage: str, episode: str) -> None:
        """A state-level stage's units in an episode exist once its states_from unit ran there."""
        sf = self.p.p.spec.stages[stage].states_from
        if not sf.startswith("source."):
            self.want_event(("u", sf, episode))

    def happened(self, ev: tuple) -> bool:
        if ev[0] == "u":
            return (ev[1], ev[2]) in self.final
        return self.group_left.get((ev[1], ev[2])) == 0

    def fire(self, ev: tuple) -> None:
        for what, stage, name in self.waiting.pop(ev, ()):
            if what == "expand":
                self.expand(stage, name)
                continue
            unit = (stage, name)
            self.left[unit] -= 1
            if self.left[unit] == 0 and (self.wanted is None or unit in self.wanted):
                self.decide_next.append(unit)

    def finalize(self, d: Decision) -> None:
        unit = (d.stage, d.partition)
        self.final.add(unit)
        self.fire(("u",) + unit)
        if d.scope.level == "state":
            g = (d.stage, d.scope.episode)
            self.group_left[g] -= 1
            if self.group_left[g] == 0:
                self.fire(("g",) + g)

    # --- deciding and running -------------------------------------------------------------
    def decide(self, unit: tuple[str, str]) -> None:
        stage, name = unit
        sc = self.scopes[unit]
        if sc.level == "dataset":  # its fan-in scans every upstream scope: read them afresh
            for _, (kind, up) in self.p.stages[stage].sorted_inputs:
                if kind == "stage":
                    self.p.forget_scopes(up)
        d = self.p.decide(stage, sc)
        self.p.decided[unit] = d
        why = self.forced_now(d) if d.status in ("fresh", "stale") else None
        if why:
            d.base = d.base or d.key
            d.key = combine([("forced", str(time.time_ns())), ("key", d.base)])
            d.status, d.reason = "stale", Reason("forced", why)
            self.forced.add(unit)
            self.p.remember(d)
            self.enqueue(d)
            return
        if d.status == "fresh":
            self.res.fresh += 1
            self.finalize(d)
        elif d.status == "blocked":
            self.res.skipped.append(d)
            self.finalize(d)
        elif d.status == "pending":  # every input was final: a bug, never a silent hang
            raise RuntimeError(f"{stage} {name}: decided while an input is pending ({d.reason})")
        else:
            self.p.remember(d)
            if d.reason is not None and d.reason.kind == "corrupt":
                self.store.remove_artifact(d.stage, d.key)  # never restore bytes that failed verify
            elif _restore(self.store, d):
                self.res.restored.append(d)
                self.finalize(d)
                return
            self.enqueue(d)

    def enqueue(self, d: Decision, again: bool = False) -> None:
        """Into the ready queue, by priority; `again`: a lost unit's retry, already counted."""
        heapq.heappush(self.runq, (-self.priority[d.stage], self.seq, d))
        self.seq += 1
        if not again:
            self.rep.queued(d)

    def was_lost(self, d: Decision) -> bool:
        return bool(self.lost) and (d.stage, d.partition) in self.lost

    def forced_now(self, d: Decision) -> str | None:
        """Why this unit is rebuilt although fresh: a --force target, or (--force-downstream)
        a reader of a forced unit; None if it is not."""
        for t in self.force:
            if t.matches(d.stage, d.scope):
                return f"--force {t.text}"
        if not self.force_downstream or not self.forced:
            return None
        for kind, stage, name in self.p.unit_deps(d.stage, d.scope):
            ups = [(stage, name)] if kind == "u" else self.group_units.get((stage, name), ())
            if any(u in self.forced for u in ups):
                return "--force-downstream: reads a forced unit"
        return None

    def commit(self, d: Decision, result: dict) -> None:
        ok = result.get("status") == "ok"
        self.store.commit_ref(Ref.of(d, "ok" if ok else "failed", digest=result.get("digest"), views=result.get("views"),
                                     partitions=result.get("partitions"), flags=result.get("flags"),
                                     error=result.get("error"), seconds=result.get("seconds", 0.0)))
        d.status = "fresh" if ok else "failed"
        self.res.unit_seconds += result.get("seconds", 0.0)
        (self.res.built.append(d) if ok else self.res.failed.append((d, result.get("error", "?"))))
        self.rep.unit_done(d, result)
        self.finalize(d)

    def worker_lost(self, batch: list[Decision], error: Exception) -> list[dict | None]:
        """The process that ran `batch` died (killed, out of memory, a crash in native code),
        and took with it whatever else it held. Each unit runs again, alone, as many times as
        the executor's `lost_retries`: an innocent unit then succeeds, and the one that kills
        its worker fails with this message. None for a unit queued again, else its failed
        result."""
        retries = getattr(self.ex, "lost_retries", 0)
        self.lost_in_a_row += 1
        if self.lost_in_a_row >= LOST_IN_A_ROW and not self.lost_error:
            self.lost_error = (f"worker lost: the workers died {self.lost_in_a_row} times in a row with no unit "
                               "ending in between, so the units left are not run (a cause no one unit has: the "
                               f"environment, the machine's memory?): {format_error(error)}")
        if self.lost_error:
            return [{"status": "failed", "error": self.lost_error}] * len(batch)
        out: list[dict | None] = []
        for d in batch:
            unit = (d.stage, d.partition)
            self.lost[unit] = self.lost.get(unit, 0) + 1
            if self.lost[unit] <= retries:
                self.enqueue(d, again=True)
                out.append(None)
            else:
                times = f" ({self.lost[unit]} times, the last time alone)" if self.lost[unit] > 1 else ""
                out.append({"status": "failed", "error": f"worker lost{times}: its process died while running this "
                            f"unit (killed, out of memory, or a crash in native code): {format_error(error)}"})
        return out

    def expected_s(self, stage: str) -> float:
        """A unit's expected seconds: this build's mean for its stage, else the refs' (1 s if unknown)."""
        total, n = self.ran[stage]
        return total / n if n else self.mean_s.get(stage, 1.0)

    def room(self, inflight: dict) -> bool:
        """Whether to submit the next ready unit now. Always while fewer than the executor's slots
        are in flight; beyond that (up to DEPTH times as many) while what is in flight is short
        work: with units of a millisecond, a worker otherwise waits on the round trip, not on work."""
        n = len(inflight)
        if self.lost:  # a unit whose worker died runs alone: if it kills the next one too, it is the cause
            head = self.was_lost(self.runq[0][2])
            if head or any(self.was_lost(d) for batch in inflight.values() for d in batch):
                return n == 0 and head
        if n < self.ex.slots:
            return True
        if self.ex.slots < 2 or n >= DEPTH * self.ex.slots:
            return False
        return self.inflight_s + self.expected_s(self.runq[0][2].stage) <= SHORT_WORK_S * self.ex.slots

    def next_batch(self) -> tuple[int, list[Decision]]:
        """The next ready unit by priority, and after it, where the executor takes batches, the
        next ones while they are all expected to be short (BATCH_S, BATCH_UNITS): units of a
        millisecond otherwise spend most of their time in the pool's round trip, one by one."""
        prio, _, d = heapq.heappop(self.runq)
        batch, work = [d], self.expected_s(d.stage)
        if getattr(self.ex, "batches", False) and not self.was_lost(d):
            while self.runq and len(batch) < BATCH_UNITS and work + self.expected_s(self.runq[0][2].stage) <= BATCH_S \
                    and not self.was_lost(self.runq[0][2]):
                d = heapq.heappop(self.runq)[2]
                batch.append(d)
                work += self.expected_s(d.stage)
        self.inflight_s += work
        return int(-prio * 1000), batch

    def run(self) -> BuildResult:
        t0 = time.time()
        inflight: dict = {}
        try:
            self.seed()
            while True:
                while self.decide_next:
                    self.decide(self.decide_next.popleft())
                while self.runq and self.room(inflight):
                    prio, batch = self.next_batch()
                    if self.lost_error:  # the workers keep dying: starting one for each unit would take hours
                        for d in batch:
                            self.inflight_s = max(0.0, self.inflight_s - self.expected_s(d.stage))
                            self.commit(d, {"status": "failed", "error": self.lost_error})
                        continue
                    tasks = [make_task(self.p, d, self.pythonpath) for d in batch]
                    if len(batch) == 1:
                        fut = self.ex.submit(execute, tasks[0], prio)
                    else:
                        fut = self.ex.submit(execute_batch, {"stage": batch[0].stage, "key": f"batch-{batch[0].key}",
                                                             "batch": tasks}, prio)
                    inflight[fut] = batch
                if not inflight:
                    if self.decide_next:  # units failed above, unsubmitted: what read them is decided next
                        continue
                    break
                for fut in self.ex.wait(set(inflight)):
                    batch = inflight.pop(fut)
                    try:
                        results = self.ex.result(fut)
                        self.lost_in_a_row = 0
                    except Exception as e:  # the worker itself died (a distributed retry ran out)
                        results = self.worker_lost(batch, e)
                    for d, result in zip(batch, results if isinstance(results, list) else [results]):
                        self.inflight_s = max(0.0, self.inflight_s - self.expected_s(d.stage)) if inflight else 0.0
                        if result is None:  # queued again
                            continue
                        ran = self.ran[d.stage]
                        ran[0] += result.get("seconds", 0.0)
                        ran[1] += 1
                        self.commit(d, result)
        except KeyboardInterrupt:
            self.res.seconds = time.time() - t0
            raise Interrupted(self.res) from None
        stuck = [u for u, n in self.left.items() if n > 0 and (self.wanted is None or u in self.wanted)]
        if stuck:  # an event that never fired: a bug in the DAG, said plainly
            raise RuntimeError(f"{len(stuck)} units never became ready, e.g. {stuck[:3]}")
        self.res.seconds = time.time() - t0
        return self.res


def _priorities(planner: Planner) -> tuple[dict[str, float], dict[str, float]]:
    """Each stage's longest path to the end of the pipeline, in seconds: its own measured mean
    unit time (from the refs; 1 s where none is known yet) plus the longest path of the stages
    that read it. And the measured means themselves, of the stages that have one."""
    total: dict[str, float] = defaultdict(float)
    count: dict[str, int] = defaultdict(int)
    for (stage, _), ref in planner.store.refs.items():
        if ref.seconds:
            total[stage] += ref.seconds
            count[stage] += 1
    known = [total[s] / count[s] for s in count]
    default = sum(known) / len(known) if known else 1.0
    readers: dict[str, list[str]] = defaultdict(list)
    for stage in planner.p.order:
        for up in planner.p.deps[stage]:
            readers[up].append(stage)
    out: dict[str, float] = {}
    for stage in reversed(planner.p.order):  # readers come later in the order
        own = total[stage] / count[stage] if count[stage] else default
        out[stage] = own + max((out[r] for r in readers[stage]), default=0.0)
    return out, {s: total[s] / n for s, n in count.items() if n}


def _restore(store: Store, d: Decision) -> bool:
    """Run cache: an artifact with this exact key is already stored (e.g. a parameter switched back)."""
    if not store.has_artifact(d.stage, d.key):
        return False
    try:
        prov = store.provenance(d.stage, d.key)
        digest = prov["doughbuild"]["output_digest"]
    except (KeyError, ValueError, OSError):
        return False
    metrics = prov.get("metrics", {})
    parts, flags = metrics.get("partitions"), metrics.get("flags")
    store.commit_ref(Ref.of(d, "ok", digest=digest, views=prov["doughbuild"].get("output_views"), partitions=parts,
                            flags=flags))
    d.status = "fresh"
    return True
