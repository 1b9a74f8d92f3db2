"""doughbuild: a make-like builder for dough-manipulation datasets.

From Python, `doughbuild.open_store(pipeline)` reads what a build made (access.py)."""

__version__ = "0.1.0"


def open_store(pipeline="pipeline.yaml"):
    """Read-only access to the store of a pipeline file (see doughbuild.access)."""
    from .access import open_store as _open  # imported on use: `import doughbuild` stays light

    return _open(pipeline)
