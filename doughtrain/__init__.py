"""doughtrain: learning dough representations and dynamics from a published doughbuild dataset."""
__version__ = "0.1.0"
