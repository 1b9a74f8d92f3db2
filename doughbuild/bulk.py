"""Bulk object creation without the cyclic garbage collector.

Loading 120,000 refs or deciding 120,000 units makes hundreds of thousands of small,
acyclic objects; each 700 of them trigger a generation-0 collection that walks the young
objects, and the older generations are walked again and again as they grow. Pausing the
collector for these phases halves a no-op plan of 10,000 episodes x 12 stages (3.0 s ->
1.7 s, benchmarks/scale.py). It is switched back on afterwards, so stage code never runs
without it, and what the phase made is frozen first (gc.freeze): those objects live as long
as the command, and the collector would otherwise walk them all again as they age. Frozen
objects are still freed by reference counting; only cycles among them would outlive it."""

from __future__ import annotations

import functools
import gc


def gc_paused(fn):
    """Run `fn` with the cyclic collector off (re-entrant: only the outermost call resumes it)."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        was_on = gc.isenabled()
        gc.disable()
        try:
            return fn(*args, **kwargs)
        finally:
            if was_on:
                gc.freeze()
                gc.enable()

    return wrapper
