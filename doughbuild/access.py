"""Read-only access to a built store from Python, for notebooks and scripts:

    import doughbuild
    store = doughbuild.open_store("demo/pipeline.yaml")
    mesh = store.artifact("mesh", "s00_e000/1")     # {"vertices": ..., "faces": ..., "attrs": {...}}

Arrays come back read-only; nothing is ever written, and a mistyped path is an error, never
a new empty store."""

from __future__ import annotations

from pathlib import Path

from .config import UsageError, load
from .store import Store


class ReadOnlyStore:
    def __init__(self, pipeline: str | Path = "pipeline.yaml"):
        self.pipeline = load(pipeline)  # SpecError naming the file when it is not there
        self.store = Store(self.pipeline.store_path, create=False)  # StoreError when nothing was built

    @property
    def stages(self) -> list[str]:
        return list(self.pipeline.order)

    def partitions(self, stage: str) -> list[str]:
        """The partitions of a stage that have a current, good artifact."""
        self._check(stage)
        return sorted(p for (s, p), r in self.store.refs.items() if s == stage and r.status == "ok")

    def artifact(self, stage: str, partition: str) -> dict:
        """The current artifact of (stage, partition): its arrays (read-only) and "attrs"."""
        ref = self._ref(stage, partition)
        art = self.store.read_artifact(stage, ref.key)
        for a in art.values():
            if hasattr(a, "flags") and hasattr(a.flags, "writeable"):
                a.flags.writeable = False
        return art

    def provenance(self, stage: str, partition: str) -> dict:
        """Who made it: parameters, code digest, input keys and digests, times, host."""
        return self.store.provenance(stage, self._ref(stage, partition).key)

    def _check(self, stage: str) -> None:
        if stage not in self.pipeline.spec.stages:
            raise UsageError(f"no stage '{stage}' in {self.pipeline.path}; stages are {self.stages}")

    def _ref(self, stage: str, partition: str):
        self._check(stage)
        ref = self.store.refs.get((stage, partition))
        if ref is None or ref.status != "ok":
            have = self.partitions(stage)
            why = "was never built" if ref is None else f"is {ref.status}: {ref.error or ''}".rstrip(": ")
            raise UsageError(f"{stage} {partition} {why} (built partitions: {', '.join(have[:5]) or 'none'}"
                             f"{' ...' if len(have) > 5 else ''})")
        return ref


def open_store(pipeline: str | Path = "pipeline.yaml") -> ReadOnlyStore:
    return ReadOnlyStore(pipeline)
