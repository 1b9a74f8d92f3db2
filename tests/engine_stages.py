"""Cheap stages for engine tests: no point clouds, just bytes and counts."""

import os
import time
from pathlib import Path

import numpy as np

from doughbuild.stage import StageError, StageParams

CALLS: list = []  # (stage, partition) per call, for in-process tests


class ScaleParams(StageParams):
    factor: float = 1.0
    states: int = 3
    fail_on: str = ""
    delay: float = 0.0
    note: str = ""  # recorded in per_state's attrs only: a metrics-only change


def read(files: list[str], partition: dict, params: ScaleParams) -> dict:
    """Episode level: sum the bytes of the episode's files; declares `states` partitions."""
    CALLS.append(("read", partition["episode"]))
    if partition["episode"] == params.fail_on:
        raise StageError(f"episode {partition['episode']}: injected failure")
    data = b"".join(Path(f).read_bytes() for f in files)
    arr = np.frombuffer(data, dtype=np.uint8).astype(np.float64) * params.factor
    return {"values": arr, "attrs": {"partitions": [str(i) for i in range(params.states)], "n": int(arr.size)}}


def per_state(read: dict, partition: dict, params: ScaleParams, seed: int) -> dict:
    """State level: a slice of the episode's values plus seeded noise (deterministic)."""
    CALLS.append(("per_state", f"{partition['episode']}/{partition['state']}"))
    if f"{partition['episode']}/{partition['state']}" == params.fail_on:
        raise StageError("injected state failure")
    if os.environ.get("ENGINE_DIE_ON") in (f"{partition['episode']}/{partition['state']}", "*"):
        os._exit(3)  # its worker process dies, as one killed or out of memory does (test_run)
    time.sleep(params.delay)
    k = int(partition["state"])
    v = read["values"]
    rng = np.random.default_rng(seed)
    return {"values": (v[k::3] * params.factor).round(6), "noise": rng.random(4),
            "attrs": {"points_in": int(v.size), "note": params.note}}


def quantize(per_state: dict, params: ScaleParams) -> dict:
    """State level: its output often does not change when the input does (early cutoff)."""
    CALLS.append(("quantize", None))
    return {"total": np.array(np.floor(per_state["values"].sum() / 1e6))}


def gather(quantize: dict, excluded: dict) -> dict:
    """Dataset level fan-in."""
    CALLS.append(("gather", None))
    names = sorted(quantize)
    return {"names": np.array(names), "totals": np.array([float(quantize[n]["total"]) for n in names]),
            "attrs": {"excluded": excluded.get("quantize", {})}}


def quantize_loudly(per_state: dict, params: ScaleParams, partition: dict) -> dict:
    """quantize, printing and warning: what a unit's log keeps."""
    import warnings

    print(f"quantizing {partition['episode']}/{partition['state']} now")
    warnings.warn("a loud warning", UserWarning)
    return quantize(per_state, params)
