"""The one exception type stages raise for bad input or a failed step.

The runner records its message verbatim (no traceback), so the message must name
the episode/file/topic/field and what was expected."""


class StageError(Exception):
    """A stage could not produce its output for this partition."""
