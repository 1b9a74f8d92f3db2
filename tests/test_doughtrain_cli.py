"""doughtrain.cli: help, one-line errors, and the fit -> evaluate -> rollout pipeline."""

import json
import subprocess
import sys

import numpy as np
import pytest

from doughtrain.cli import main
from doughtrain.data import load_dataset
from doughtrain.synthetic import write_synthetic
from tests.support.helptext import markup_losses


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return write_synthetic(tmp_path_factory.mktemp("pub"), episodes=4, states_per_episode=3, n_points=64,
                           n_dense=300, test_episodes=1)


def _run(argv, capsys):
    with pytest.raises(SystemExit) as e:
        main(argv)
    out = capsys.readouterr()
    return e.value.code, out.out, out.err


@pytest.mark.parametrize("cmd", [[], ["fit-ae"], ["fit-dynamics"], ["evaluate"], ["rollout"], ["info"]])
def test_help(cmd, capsys):
    code, out, _ = _run(cmd + ["--help"], capsys)
    assert code == 0 and "Usage" in out
    if not cmd:
        for name in ("fit-ae", "fit-dynamics", "evaluate", "rollout"):
            assert name in out


def test_help_text_survives_rich_markup():
    from typer.main import get_command

    from doughtrain.cli import app

    assert markup_losses(get_command(app)) == []


def test_choices_and_defaults_come_from_the_registries_and_train_config(capsys, monkeypatch):
    from doughtrain.models import BACKBONES, DECODERS, DYNAMICS_MODELS, ENCODERS, STRATEGIES
    from doughtrain.train import MODEL_DEFAULTS, TrainConfig
    monkeypatch.setenv("COLUMNS", "250")
    _, out, _ = _run(["fit-dynamics", "--help"], capsys)
    flat = " ".join(out.split())
    for names in (ENCODERS, DECODERS, DYNAMICS_MODELS, BACKBONES, STRATEGIES):
        for name in names:
            assert name in flat
    assert f"{TrainConfig().batch_size} (latent), {MODEL_DEFAULTS['displacement']['batch_size']} (displacement)" in flat
    assert "--val-fraction" in flat and "--horizon" in flat and "--emd-weight" in flat
    import doughtrain.cli as cli
    src = open(cli.__file__).read()
    assert '"point-transformer"' not in src and "steps: int = typer.Option" not in src


def test_bad_dataset_is_one_line_without_traceback(tmp_path, capsys):
    target = tmp_path / "missing"
    r = subprocess.run([sys.executable, "-m", "doughtrain", "fit-ae", "--dataset", str(target)],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2
    assert r.stderr.startswith("doughtrain: error: ") and "Traceback" not in r.stderr and str(target) in r.stderr
    (tmp_path / "notzarr").mkdir()
    code, _, err = _run(["info", "--dataset", str(tmp_path / "notzarr")], capsys)
    assert code == 2 and "not a published dataset" in err and "Traceback" not in err


def test_fit_evaluate_rollout(dataset, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    common = ["--dataset", str(dataset), "--steps", "2", "--eval-every", "1", "--batch-size", "4", "--device", "cpu",
              "--threads", "1", "--val-fraction", "0.3"]
    code, out, _ = _run(["fit-ae", *common, "--latent-size", "32"], capsys)
    assert code in (0, None) and "resampling floor" in out
    ae = tmp_path / "runs" / "ae-pointnet-mlp-volumetric"
    for f in ("config.json", "checkpoints/best.pt", "checkpoints/last.pt", "history.json", "metrics.json"):
        assert (ae / f).is_file(), f
    code, out, _ = _run(["fit-dynamics", *common, "--strategy", "B", "--ae", str(ae), "--out", "dyn"], capsys)
    assert "no change" in out and "push prior" in out and "splice oracle" in out
    m = json.loads((tmp_path / "dyn" / "metrics.json").read_text())
    rows = {r["label"]: r for r in m["table"]}
    assert {"no change", "push prior", "resampling floor", "splice oracle (10 mm)"} <= set(rows)
    assert rows["no change"]["ratio_to_no_change"] == 1.0 and rows["no change"]["gap_closed"] == 0.0
    model = next(r for r in m["table"] if r["kind"] == "model")
    assert model["cd_mm2"] == pytest.approx(model["cd"] * (m_scale(tmp_path / "dyn") * 1000) ** 2)
    assert model["selected_on"] == "val"
    for f in ("plots/examples.png", "plots/training.png"):
        assert (tmp_path / "dyn" / f).is_file(), f
    code, out, _ = _run(["fit-dynamics", *common, "--strategy", "B", "--ae", str(ae), "--out", "dyn", "--steps", "3",
                         "--resume"], capsys)
    assert json.loads((tmp_path / "dyn" / "history.json").read_text())["val"][-1][0] == 3
    best = (tmp_path / "dyn" / "metrics.json").read_text()
    code, out, _ = _run(["evaluate", "dyn", "--checkpoint", "last", "--json"], capsys)
    got = json.loads(out)
    assert next(r for r in got["table"] if r["kind"] == "model")["step"] == 3
    # the last checkpoint's numbers go beside fit's, never over them
    assert (tmp_path / "dyn" / "metrics.json").read_text() == best
    assert json.loads((tmp_path / "dyn" / "metrics-last.json").read_text())["checkpoint"] == "last"
    code, out, _ = _run(["fit-dynamics", *common, "--model", "displacement", "--out", "disp"], capsys)
    assert "displacement mlp" in out
    code, out, _ = _run(["evaluate", "disp", "dyn", str(ae), "--save-predictions", "p.npz"], capsys)
    assert code == 2
    code, out, _ = _run(["evaluate", "disp", "dyn", str(ae), "--out", "all.json"], capsys)
    labels = [r["label"] for r in json.loads((tmp_path / "all.json").read_text())["table"]]
    assert any(x.startswith("AE cap") for x in labels) and any(x.startswith("latent B") for x in labels)
    code, out, _ = _run(["rollout", "dyn", "disp", "--dataset", str(dataset), "--horizon", "2"], capsys)
    r = json.loads((tmp_path / "dyn" / "rollout.json").read_text())
    assert r["split"] == "test" and r["horizon"] == 2 and len(r["per_step"]["no_change"]) == 2
    assert {"push_prior", "no_change"} <= set(r["per_step"]) and len(r["per_step"]) == 4
    ds = load_dataset(dataset)                              # windows named by episode and state, not row
    test_eps = {ds.episode_name[ds.episode_of_state[i]] for i in np.flatnonzero(ds.state_split() == "test")}
    assert len(r["windows"]["list"]) == r["windows"]["starts"] > 0
    assert {e["episode"] for e in r["windows"]["list"]} <= test_eps
    assert all(isinstance(e["state"], int) and 1 <= e["grasps"] <= 2 for e in r["windows"]["list"])
    assert (tmp_path / "dyn" / "plots" / "rollout_cd.png").is_file()
    code, _, err = _run(["fit-dynamics", *common, "--strategy", "A", "--loss", "latent", "--out", "x"], capsys)
    assert code == 2 and "needs --strategy B" in err


def m_scale(run):
    return json.loads((run / "config.json").read_text())["normaliser"]["scale"]


def test_displacement_on_a_dataset_without_the_gripper_is_one_clear_line(tmp_path, capsys):
    old = write_synthetic(tmp_path, episodes=3, states_per_episode=3, n_points=32, n_dense=100, test_episodes=1,
                          gripper=False)
    code, _, err = _run(["fit-dynamics", "--dataset", str(old), "--model", "displacement", "--out",
                         str(tmp_path / "run"), "--steps", "1"], capsys)
    assert code == 2 and "'gripper' is missing" in err and str(old / "v1.zarr") in err and "Traceback" not in err
    assert not (tmp_path / "run" / "checkpoints").exists()


def test_help_renders_at_a_readable_width_in_a_pipe():
    import os
    env = {k: v for k, v in os.environ.items() if k != "COLUMNS"}
    for module in ("doughtrain.cli", "doughbuild.cli"):
        r = subprocess.run([sys.executable, "-m", module, "--help"], capture_output=True, text=True, env=env, timeout=120)
        assert r.returncode == 0
        assert 60 <= max(len(line) for line in r.stdout.splitlines()) <= 100, module
