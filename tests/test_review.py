"""Review decisions drive the build: per-state --set rebuilds only that state; rejections reach publish."""

import subprocess
import sys


from stages.publish import PublishParams, publish
from tests.support.build import built, run
from tests.support.publish import fake_inputs


def cli(*args):
    return subprocess.run([sys.executable, "-m", "doughbuild.cli", *args], capture_output=True, text=True)


def test_review_set_rebuilds_only_that_state(engine_project):
    run(engine_project)
    out = cli("review", "e2/1", "--set", "per_state.factor=4", "--reason", "mesh looked off", "-p", str(engine_project))
    assert out.returncode == 0, out.stderr
    assert (engine_project.parent / "reviews.yaml").exists()
    res, _ = run(engine_project)
    assert {x for x in built(res) if x[0] == "per_state"} == {("per_state", "e2/1")}
    assert {p for s, p in built(res) if s in ("per_state", "quantize")} <= {"e2/1"}


def test_review_errors_are_clear(engine_project):
    out = cli("review", "nope/1", "reject", "-p", str(engine_project))
    assert out.returncode == 2 and "no episode 'nope'" in out.stderr
    out = cli("review", "e1", "maybe", "-p", str(engine_project))
    assert out.returncode == 2 and "accept or reject" in out.stderr
    out = cli("review", "e1/0", "--set", "per_state.nope=1", "-p", str(engine_project))
    assert out.returncode == 2 and "per_state" in out.stderr and "nope" in out.stderr


def test_rejection_drops_state_and_episode_from_publish():
    kf, sh, vo, de, ex = fake_inputs()
    out = publish(kf, sh, vo, de, ex, PublishParams(rejected={"s00_e000/1": "volume lost", "s00_e002": "bad"}))
    assert list(out["meta/episode_name"]) == ["s00_e000", "s00_e001"]
    assert list(out["meta/state_index"][:3]) == [0, 2, 3]
    assert out["attrs"]["excluded"]["why"]["s00_e000/1"] == "rejected: volume lost"
    assert not out["data/has_action"][0]  # state 0's successor was rejected
