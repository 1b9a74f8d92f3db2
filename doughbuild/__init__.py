"""doughbuild: a make-like builder for dough-manipulation datasets."""

__version__ = "0.1.0"
