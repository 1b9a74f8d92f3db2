"""What the benchmarks share: the `doughbuild` command, best-of timing, the simulated rig's
recordings, and the synthetic projects and inputs more than one benchmark builds.

A benchmark run as `python benchmarks/X.py` puts the repository first on sys.path (its
directory would otherwise shadow the `stages` package with benchmarks/stages.py), then
imports from here:

    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from benchmarks.common import REPO, doughbuild, best_of  # noqa: E402

Nothing here imports tests/: benchmarks and tests share no code.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from doughbuild.workerenv import THREAD_VARIABLES

REPO = Path(__file__).resolve().parents[1]
ONE_THREAD = {name: "1" for name in THREAD_VARIABLES}  # one OpenMP/BLAS thread, as each -j 2 worker gets


def replay_task(planner, decision, tag: str) -> dict:
    """A unit's task as the runner sends it, under a key of its own: run again (run.execute),
    it writes its artifact afresh beside the build's (`doughbuild gc` removes it)."""
    from doughbuild.run import make_task

    task = make_task(planner, decision)
    task["key"] += f"-replay{tag}"
    return task


# --- the doughbuild command ------------------------------------------------------------------

class DoughbuildFailed(SystemExit):
    """A `doughbuild` command that failed: the message names the command, its exit status and
    the end of its stderr. A SystemExit, so a benchmark stops with the message, not a traceback."""


def doughbuild_argv(*args: str) -> list[str]:
    """The command line of this venv's own `doughbuild` (`python -m doughbuild.cli` where the
    venv has no such script) with `args`."""
    exe = Path(sys.executable).with_name("doughbuild")
    head = [str(exe)] if exe.exists() else [sys.executable, "-m", "doughbuild.cli"]
    return head + [str(a) for a in args]


def doughbuild_env(env: dict[str, str] | None = None) -> dict[str, str]:
    """The environment a `doughbuild` command runs in: this one, with the repository first on
    PYTHONPATH (so the command imports this checkout's packages, as `python -m` from the
    repository did), and `env` on top."""
    path = os.pathsep.join(p for p in (str(REPO), os.environ.get("PYTHONPATH", "")) if p)
    return {**os.environ, "PYTHONPATH": path, **(env or {})}


def _tail(text: str | None, n: int = 2000) -> str:
    text = (text or "").strip()
    return text if len(text) <= n else "..." + text[-n:]


def failure(out: subprocess.CompletedProcess, why: str | None = None) -> DoughbuildFailed:
    cmd = " ".join(str(a) for a in out.args)
    return DoughbuildFailed(f"`{cmd}` {why or f'exited {out.returncode}'}:\n{_tail(out.stderr) or '(no stderr)'}")


def doughbuild(*args, check: bool = True, env: dict[str, str] | None = None, cwd: Path | None = None,
               timeout: float | None = None) -> subprocess.CompletedProcess:
    """Run `doughbuild *args`, stdout and stderr captured as text. With `check`, a non-zero exit
    raises DoughbuildFailed with the command's stderr; without, the caller reads `returncode`."""
    out = subprocess.run(doughbuild_argv(*args), capture_output=True, text=True, env=doughbuild_env(env),
                         cwd=cwd, timeout=timeout)
    if check and out.returncode != 0:
        raise failure(out)
    return out


def start_doughbuild(*args, env: dict[str, str] | None = None, **popen) -> subprocess.Popen:
    """`doughbuild *args` started in the background (to kill it, say); output discarded unless
    `popen` says otherwise."""
    popen = {"stdout": subprocess.DEVNULL, "stderr": subprocess.DEVNULL, **popen}
    return subprocess.Popen(doughbuild_argv(*args), env=doughbuild_env(env), **popen)


def json_output(out: subprocess.CompletedProcess) -> Any:
    """What a `--json` command printed: all of its stdout, or else its last line that parses as
    JSON. DoughbuildFailed with the command's stderr when there is none."""
    text = (out.stdout or "").strip()
    for candidate in (text, *reversed(text.splitlines())):
        if candidate.startswith(("{", "[")):
            try:
                return json.loads(candidate)
            except ValueError:
                continue
    raise failure(out, f"printed no JSON (exit {out.returncode})")


# --- timing ------------------------------------------------------------------------------------

@dataclass
class Timing:
    """Seconds of every run of one function, and its last result."""
    times: list[float] = field(default_factory=list)
    result: Any = None

    @property
    def best(self) -> float:
        return min(self.times)

    @property
    def worst(self) -> float:
        return max(self.times)


def timed(fn: Callable[[], Any]) -> tuple[float, Any]:
    """Seconds of one call of fn, and what it returned."""
    t = time.perf_counter()
    result = fn()
    return time.perf_counter() - t, result


def noop_timings(p: Path, repeats: int, *fns: Callable[[], Any]) -> list[Timing]:
    """The whole no-op `doughbuild build -q --json` of pipeline `p` both ways, alternated with
    `fns`: answered by the no-op stamp (doughbuild/noop.py; what a build after a no-op build
    does), and planned in full (the stamp file removed first: what the first no-op after a
    build does, and what `status` or a build with targets pays). The stamp is kept first: a
    store that changed within noop.MARGIN_S keeps none, so that long is waited out. Each
    result is the command's JSON; the stamped one is checked to have used the stamp."""
    from doughbuild import noop

    store = p.parent / "artifacts" / "store.zarr"
    time.sleep(noop.MARGIN_S + 0.2)
    doughbuild("build", "-q", "-p", p)
    if not (store / noop.FILE).exists():
        raise SystemExit(f"a no-op build of {p} kept no stamp in {store / noop.FILE}")

    def stamped():
        return json_output(doughbuild("build", "-q", "--json", "-p", p))

    def planned():
        (store / noop.FILE).unlink(missing_ok=True)
        return json_output(doughbuild("build", "-q", "--json", "-p", p))  # and keeps the stamp again

    out = timings(repeats, stamped, planned, *fns)
    if not (out[0].result["stamped"] and not out[1].result["stamped"] and out[0].result["built"] == 0):
        raise SystemExit(f"no-op builds of {p}: stamped {out[0].result}, planned {out[1].result}")
    return out


def timings(repeats: int, *fns: Callable[[], Any]) -> list[Timing]:
    """`repeats` rounds, each calling every one of `fns` in turn: on a shared machine the fastest
    run is the one least disturbed by other work, and alternating gives each the same chances."""
    out = [Timing() for _ in fns]
    for _ in range(repeats):
        for fn, timing in zip(fns, out):
            seconds, timing.result = timed(fn)
            timing.times.append(seconds)
    return out


def best_of(repeats: int, fn: Callable[[], Any]) -> tuple[float, Any]:
    """Fastest seconds of `repeats` calls of fn, and its last result."""
    (timing,) = timings(repeats, fn)
    return timing.best, timing.result


# --- the simulated rig -------------------------------------------------------------------------

SIMULATION_SUMMARY = "benchmark-summary.json"


@dataclass
class Recordings:
    """The rig's recordings under `root`: `summary` is doughrig.simulate's (None for recordings
    simulated without one saved); `seconds` how long simulating took, None when reused."""
    root: Path
    summary: dict | None
    seconds: float | None

    @property
    def simulated(self) -> bool:
        return self.seconds is not None


def simulate_unless_recorded(root: Path, **settings) -> Recordings:
    """Simulate the rig into `root` (doughrig.simulate(root, **settings)) unless it already holds
    recordings (root/recordings), which are then reused as they are. The summary is saved
    beside them (SIMULATION_SUMMARY) and read back on reuse; the caller checks, where it
    matters, that reused recordings have the settings it wants."""
    root = Path(root)
    saved = root / SIMULATION_SUMMARY
    if (root / "recordings").exists():
        return Recordings(root, json.loads(saved.read_text()) if saved.exists() else None, None)
    import doughrig

    seconds, summary = timed(lambda: doughrig.simulate(root, **settings))
    saved.write_text(json.dumps(summary))
    return Recordings(root, summary, seconds)


def rig_recording_spec():
    """The rig's RECORDING_SPEC facts in this project's recording schema (a RecordingSpec).

    The same translation as tests/support/rig.py's, which benchmarks do not import."""
    from doughrig import RECORDING_SPEC as rig
    from stages.lib.recording import RecordingSpec

    cams = [{"name": name, "kind": c["mount"], "color": c["color_topic"], "depth": c["depth_topic"],
             "camera_info": c["color_info_topic"], "depth_scale": c["depth_scale_m"], "depth_range": c["depth_range_m"]}
            for name, c in rig["cameras"].items()]
    r = rig["robot"]
    robot = {"joint_states": r["joint_states_topic"], "tf": r["tf_topic"], "tf_static": r["tf_static_topic"],
             "finger_joints": r["finger_joints"], "base_frame": r["base_frame"], "hand_frame": r["hand_frame"],
             "tcp_frame": r["tcp_frame"]}
    # the rig states how far each PC's clock runs ahead; the spec wants what to add
    offsets = {f"{bag}.bag": -b["clock_offset_s"] for bag, b in rig["bags"].items() if b["clock_offset_s"]}
    return RecordingSpec(cameras=cams, robot=robot, clock_offsets=offsets)


def rig_episode(root: Path, summary: dict, i: int):
    """Episode i of a simulation: its name, bags, its session's calibration files, ground truth."""
    e = summary["episodes"][i]
    bags = sorted(str(root / f) for f in e["files"].values())
    session = next(s for s in summary["sessions"] if s["name"] == e["session"])
    calibration = sorted(str(root / f) for f in session["calibration"])
    return e["name"], bags, calibration, np.load(root / e["ground_truth"])


# --- synthetic projects and inputs -------------------------------------------------------------

def pipeline_text(stages: int, busy: float = 0.0) -> str:
    """A chain of `stages` cheap stand-in stages (benchmarks/engine_stages.py) per episode."""
    lines = [f"pythonpath: [{REPO}]", "sources:", '  rec: {glob: "rec/{session}/{episode}/*.bin"}', "stages:",
             '  s00: {function: "benchmarks.engine_stages:first", partition: episode, inputs: {files: source.rec}}']
    for i in range(1, stages):
        lines.append(f'  s{i:02d}: {{function: "benchmarks.engine_stages:step", partition: episode, '
                     f'inputs: {{prev: s{i - 1:02d}}}, params: {{busy: {busy}}}}}')
    return "\n".join(lines) + "\n"


def make_project(root: Path, episodes: int, stages: int, busy: float = 0.0) -> Path:
    """`episodes` one-file recordings and pipeline_text's pipeline under root; its pipeline.yaml."""
    for e in range(episodes):
        d = root / "rec" / "s0" / f"e{e:05d}"
        d.mkdir(parents=True, exist_ok=True)
        (d / "a.bin").write_bytes(e.to_bytes(4, "little"))
    p = root / "pipeline.yaml"
    p.write_text(pipeline_text(stages, busy))
    return p


def publish_inputs(states: int, per_episode: int = 5, dense: int = 8000):
    """Synthetic inputs of the publish stage, of the real shapes: key frames with 11-D actions,
    1024 x 3 shell and volumetric clouds and `dense`-point dense clouds per state."""
    rng = np.random.default_rng(0)
    kf, sh, vo, de = {}, {}, {}, {}
    for e in range(states // per_episode):
        ep = f"s00_e{e:04d}"
        kf[ep] = {"actions": rng.normal(size=(per_episode - 1, 11)).astype(np.float32),
                  "attrs": {"partitions": [str(k) for k in range(per_episode)], "session": "s00"}}
        for k in range(per_episode):
            p = f"{ep}/{k}"
            sh[p] = {"points": rng.normal(size=(1024, 3)).astype(np.float32)}
            vo[p] = {"points": rng.normal(size=(1024, 3)).astype(np.float32)}
            de[p] = {"points": rng.normal(size=(dense, 3)).astype(np.float32)}
    return kf, sh, vo, de
