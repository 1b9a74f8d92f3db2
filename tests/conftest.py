import sys
import textwrap
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared"
REAL = SHARED / "real"
sys.path.insert(0, str(REPO))

ENGINE_PIPELINE = """
pythonpath: [{repo}]
sources:
  rec: {{glob: "rec/{{session}}/{{episode}}/*.bin"}}
stages:
  read: {{function: "tests.engine_stages:read", partition: episode, inputs: {{files: source.rec}}}}
  per_state:
    function: "tests.engine_stages:per_state"
    partition: state
    states_from: read
    inputs: {{read: read}}
  quantize: {{function: "tests.engine_stages:quantize", partition: state, states_from: read, inputs: {{per_state: per_state}}}}
  gather: {{function: "tests.engine_stages:gather", partition: dataset, inputs: {{quantize: quantize}}}}
{extra}
"""


def write_engine_project(root: Path, episodes=("e1", "e2", "e3"), extra: str = "") -> Path:
    for i, e in enumerate(episodes):
        d = root / "rec" / "s1" / e
        d.mkdir(parents=True, exist_ok=True)
        (d / "a.bin").write_bytes(bytes((i * 7 + j) % 251 for j in range(3000)))
    p = root / "pipeline.yaml"
    p.write_text(textwrap.dedent(ENGINE_PIPELINE.format(repo=REPO, extra=extra)))
    return p


@pytest.fixture
def engine_project(tmp_path):
    return write_engine_project(tmp_path)


@pytest.fixture(scope="session")
def demo_dir(tmp_path_factory):
    """A small simulated demo (2 episodes of 3 grasps), built and published once per test run.

    Tests that change it (reviews, overrides) must put it back as they found it."""
    import json
    import shutil
    import subprocess

    import doughrig as rig

    d = tmp_path_factory.mktemp("demo")
    rig.simulate(d, episodes=2, seed=1, grasps=(3, 3))
    shutil.copyfile(REPO / "pipeline.yaml", d / "pipeline.yaml")
    out = subprocess.run([sys.executable, "-m", "doughbuild.cli", "publish", "-q", "--json", "-j", "2",
                          "-p", str(d / "pipeline.yaml")], capture_output=True, text=True, timeout=900)
    info = json.loads(out.stdout) if out.stdout.strip() else {}
    assert "path" in info, out.stderr
    return d
