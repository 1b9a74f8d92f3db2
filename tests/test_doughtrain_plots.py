"""doughtrain.plots: the example figure says what it shows."""

import numpy as np

from doughtrain import plots


def test_examples_have_a_title_row_names_and_a_legend(monkeypatch, tmp_path):
    saved = {}
    monkeypatch.setattr(plots, "_save", lambda fig, path: saved.update(fig=fig))
    rng = np.random.default_rng(0)
    samples = [{"initial P_t": rng.normal(size=(50, 3)) * 0.01, "truth P_t+1": rng.normal(size=(50, 3)) * 0.01,
                "prediction": rng.normal(size=(50, 3)) * 0.01, "_name": f"e{i:03d} state {i}"} for i in range(2)]
    plots.plot_examples(tmp_path / "x.png", samples, title="disp: example")
    fig = saved["fig"]
    assert fig._suptitle.get_text() == "disp: example"
    assert [t.get_text() for t in fig.legends[0].get_texts()] == ["initial P_t", "truth P_t+1", "prediction"]
    assert [fig.axes[6 * r].get_ylabel() for r in range(2)] == ["e000 state 0", "e001 state 1"]
