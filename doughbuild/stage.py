"""The stage API: the only part of the engine that stage modules import.

A stage is a plain function of its inputs (upstream artifacts or source file lists) and a
`params` model derived from `StageParams`; it returns a dict of numpy arrays plus an
optional "attrs" dict of JSON-able metrics. The engine fills the reserved arguments:
`partition` (the partition's names), `seed` (from the partition and the stage's data
inputs, never the code), `excluded` (fan-in stages: upstream partitions left out and why).

A stage that cannot produce its output raises `StageError` with a message naming the
episode, file, topic or field and what was expected. The runner records the message
verbatim under the pipeline's stage name, so messages do not repeat the stage's name."""

from pydantic import BaseModel, ConfigDict

RESERVED = frozenset({"params", "partition", "seed", "excluded"})


class StageError(Exception):
    """A stage could not produce its output for this partition."""


class StageParams(BaseModel):
    """Base of every parameter model: unknown keys in a config are errors, not ignored.
    The engine refuses a params model that allows unknown keys."""

    model_config = ConfigDict(extra="forbid")
