"""The error types the CLI reports as one line (no traceback).

Each message names the object (path, array, run folder, option), the problem and the fix."""


class DoughtrainError(Exception):
    """Base class: a user-facing problem with input, configuration or a run folder."""


class DatasetError(DoughtrainError):
    """The dataset path or its contents do not match the published format."""


class RunError(DoughtrainError):
    """A run folder, checkpoint or option combination cannot be used."""
