"""Synthetic inputs of the publish stage: key frames with actions, and shell, volumetric and
dense clouds per state, some states left out as excluded."""

import numpy as np


def fake_inputs(episodes=("s00_e000", "s00_e001", "s00_e002"), states=4, drop=()):
    rng = np.random.default_rng(0)
    kf, shell, vol, dense = {}, {}, {}, {}
    for e in episodes:
        acts = rng.normal(size=(states - 1, 11)).astype(np.float32)
        kf[e] = {"actions": acts, "attrs": {"partitions": [str(i) for i in range(states)], "session": "s00"}}
        for k in range(states):
            p = f"{e}/{k}"
            if p in drop:
                continue
            shell[p] = {"points": rng.normal(size=(1024, 3)).astype(np.float32), "attrs": {}}
            vol[p] = {"points": rng.normal(size=(1024, 3)).astype(np.float32), "attrs": {}}
            dense[p] = {"points": rng.normal(size=(100 + k, 3)).astype(np.float32), "attrs": {}}
    excluded = {"shell": {p: "outliers: 3 of 900 points kept" for p in drop}}
    return kf, shell, vol, dense, excluded
