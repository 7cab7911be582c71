"""The benchmark figures: what a reader compares across panels must mean the same in each."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt

from hil_bridge import plots


def test_regret_plot_gives_each_method_one_colour_in_every_panel(tmp_path, monkeypatch) -> None:
    # bench regret runs SFGP once and appends it to the later studies, so the methods come in
    # another order there; the colours must not follow that order
    monkeypatch.setattr(plt, "close", lambda *a, **k: None)
    runs = [[0.3, 0.1, 0.05], [0.3, 0.2, 0.04]]
    studies = {"a": {"ar1": runs, "sfgp": runs, "_meta": {}}, "b": {"sfgp": runs, "ar1": runs}}
    plots.plot_regret(studies, tmp_path / "r.png", "t", {"ar1": "AR1", "sfgp": "SFGP"})
    fig = plt.gcf()
    colours = [{ln.get_label(): ln.get_color() for ln in ax.get_lines()} for ax in fig.axes]
    assert (tmp_path / "r.png").is_file()
    assert colours[0] == colours[1]
    assert colours[0]["AR1"] != colours[0]["SFGP"]
    legends = [[t.get_text() for t in ax.get_legend().get_texts()] for ax in fig.axes]
    assert legends[0] == legends[1] == ["AR1", "SFGP"]
    plt.close(fig)
