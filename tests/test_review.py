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


def test_review_list_remove_and_unset(engine_project):
    import json

    run(engine_project)
    p = ("-p", str(engine_project))
    assert cli("review", "e1/0", "--set", "per_state.factor=4", *p).returncode == 0
    assert cli("review", "e1", "reject", "--reason", "blurry", *p).returncode == 0
    rows = json.loads(cli("review", "--list", "--json", *p).stdout)
    assert [(r["target"], r["decision"], r["set"]) for r in rows] == [
        ("e1", "reject", {}), ("e1/0", None, {"per_state.factor": 4})]
    listed = cli("review", "--list", *p).stdout
    assert "e1/0" in listed and "--set per_state.factor=4" in listed and "reject" in listed and "blurry" in listed
    assert [r["target"] for r in json.loads(cli("review", "--list", "e1/0", "--json", *p).stdout)] == ["e1/0"]

    out = cli("review", "e1", "--remove", *p)
    assert out.returncode == 0, out.stderr
    assert [r["target"] for r in json.loads(cli("review", "--list", "--json", *p).stdout)] == ["e1/0"]
    out = cli("review", "e1", "--remove", *p)
    assert out.returncode == 2 and "e1 has no accept/reject decision to remove" in out.stderr
    out = cli("review", "e1/0", "--remove", *p)   # an override is not a decision: say how it goes
    assert out.returncode == 2 and "its overrides go with --unset per_state.factor" in out.stderr
    out = cli("review", "e1/0", "--unset", "per_state.nope", *p)
    assert out.returncode == 2 and "no --set per_state.nope" in out.stderr and "per_state.factor" in out.stderr
    res, _ = run(engine_project)
    assert ("per_state", "e1/0") in built(res)  # the override is in force
    out = cli("review", "e1/0", "--unset", "per_state.factor", *p)
    assert out.returncode == 0, out.stderr
    assert "no decisions in force" in cli("review", "--list", *p).stdout
    plan = json.loads(cli("build", "--dry-run", "--json", *p).stdout)
    assert {(t["stage"], t["partition"]) for t in plan["tasks"]} >= {("per_state", "e1/0")}
    assert all(t["reason"]["kind"] in ("override", "params", "upstream") for t in plan["tasks"])
    res, _ = run(engine_project)
    assert res.restored and not res.built  # back to the unreviewed keys: the run cache has them
    assert (engine_project.parent / "reviews.yaml").read_text().count("target:") == 4  # set, reject, remove, unset: the history stays
    out = cli("review", "e1", *p)
    assert out.returncode == 2 and "--remove" in out.stderr
    out = cli("review", *p)
    assert out.returncode == 2 and "--list" in out.stderr


def readme_review_example() -> list[str]:
    """The README's per-state override example, as written (EPISODE/STATE filled in)."""
    import re
    from pathlib import Path

    readme = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    line = re.search(r"`doughbuild review EPISODE/STATE (--set [^`]+)`", readme)
    assert line, "README: the review --set example"
    return line.group(1).split()


def test_readme_review_set_example_on_the_demo(demo_dir):
    """`doughbuild review EPISODE/STATE --set ...` as the README writes it:
    recorded, it makes only that state's mesh and what reads it stale; --unset undoes it."""
    import json

    reviews = demo_dir / "reviews.yaml"
    assert not reviews.exists()
    p = ("-p", str(demo_dir / "pipeline.yaml"))

    def planned():
        plan = json.loads(cli("build", "--dry-run", "--json", *p).stdout)
        return {(t["stage"], t["partition"]): t["reason"]["kind"] for t in plan["tasks"]}

    args = readme_review_example()
    try:
        before = planned()
        out = cli("review", "s00_e000/1", *args, *p)
        assert out.returncode == 0, out.stderr
        stale = {k: v for k, v in planned().items() if k not in before}
        key = args[1].split("=")[0]
        stage = key.split(".")[0]
        assert stale.get((stage, "s00_e000/1")) == "override"
        # other states only through the episode's volume prior: their mesh choice and below
        others = {(s, part) for s, part in stale if part.startswith("s00_e000/") and part != "s00_e000/1"}
        assert {s for s, _ in others} <= {"mesh_choice", "inside_sample", "refine", "fps_volume"}
        assert {part for _, part in stale} - {part for _, part in others} <= {"s00_e000/1", "s00_e000", "all"}
        listed = cli("review", "--list", *p).stdout
        assert "s00_e000/1" in listed and key in listed
        out = cli("review", "s00_e000/1", "--unset", key, *p)
        assert out.returncode == 0, out.stderr
        assert planned() == before
    finally:
        reviews.unlink(missing_ok=True)


def test_readme_review_set_example_builds_on_the_demo(demo_dir):
    import json

    reviews = demo_dir / "reviews.yaml"
    p = ("-p", str(demo_dir / "pipeline.yaml"))
    try:
        assert cli("review", "s00_e000/1", *readme_review_example(), *p).returncode == 0
        out = json.loads(cli("build", "-q", "--json", "--episodes", "s00_e000", *p).stdout)
        assert out["failed"] == 0, out["failures"]
    finally:
        reviews.unlink(missing_ok=True)
        cli("build", "-q", *p)
