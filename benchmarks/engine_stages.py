"""Cheap stand-in stages for the engine benchmarks: the engine's cost, not the work's."""

import time

import numpy as np

from doughbuild.stage import StageParams


class P(StageParams):
    step: int = 0
    busy: float = 0.0


def first(files: list[str], params: P) -> dict:
    return {"n": np.array(len(files) + params.step)}


def step(prev: dict, params: P) -> dict:
    t = time.perf_counter()
    while time.perf_counter() - t < params.busy:  # a CPU-bound stand-in, not a sleep
        pass
    return {"n": np.array(int(prev["n"]) + 1 + params.step)}
