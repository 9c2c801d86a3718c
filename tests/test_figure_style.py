"""Figure polish that a glance at a PNG would catch: one label style per log axis, no
marker on the frame, legend markers drawn as the points are, words on the y-axes."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

from jaxcompact import figures  # noqa: E402


@pytest.fixture
def fig():
    figure, ax = plt.subplots()
    yield figure, ax
    plt.close(figure)


def _labels(axis, minor=False):
    axis.figure.canvas.draw()
    return [t.get_text() for t in axis.get_ticklabels(minor=minor) if t.get_text()]


def test_a_narrow_log_axis_labels_decades_and_steps_alike(fig):
    figure, ax = fig
    ax.plot([0.03, 0.8], [1, 2], "o")
    ax.set_xscale("log")
    figures._tidy_log_axes(figure)
    labels = _labels(ax.xaxis) + _labels(ax.xaxis, minor=True)
    assert "$0.1$" in labels and "$0.2$" in labels and "$0.5$" in labels
    assert not any("10^" in label for label in labels), labels


def test_a_wide_log_axis_keeps_powers_of_ten_only(fig):
    figure, ax = fig
    ax.plot([1e-5, 1e2], [1, 2], "o")
    ax.set_xscale("log")
    figures._tidy_log_axes(figure)
    assert _labels(ax.xaxis, minor=True) == []
    assert all("10^" in label for label in _labels(ax.xaxis))


def test_a_marker_on_the_frame_gets_a_margin_and_a_cut_one_stays_cut(fig):
    figure, ax = fig
    ax.scatter([1.0, 2.0, 3.0], [0.0, 5.0, 10.0])
    ax.set_ylim(0.0, 10.0)  # both end points on the frame
    ax.set_xlim(0.0, 2.5)  # the third point cut on purpose
    figures._pad_edges(figure)
    lo, hi = ax.get_ylim()
    assert lo < -0.3 and hi > 10.3
    assert ax.get_xlim()[1] == 2.5


def test_log_axis_margin_is_taken_in_decades(fig):
    figure, ax = fig
    ax.scatter([1.0, 10.0], [1e-3, 1e3])
    ax.set_yscale("log")
    ax.set_ylim(1e-3, 1e3)
    figures._pad_edges(figure)
    lo, hi = ax.get_ylim()
    assert np.log10(1e-3 / lo) == pytest.approx(0.24) and np.log10(hi / 1e3) == pytest.approx(0.24)


def _e_vs_p(**columns):
    """The e-vs-p figure of four main-family runs at two sigma_c and two p."""
    n = 4
    table = {"run_id": np.array([f"r{i}" for i in range(n)]), "family": np.array(["main"] * n),
             "flags": np.array([""] * n, dtype=object), "used": np.ones(n, bool),
             "pressure": np.array([0.01, 0.1, 0.01, 0.1]),
             "sigma_c": np.array([1.0, 1.0, 2.0, 2.0]), "sigma_e": np.full(n, 1e4),
             "void_ratio": np.array([1.0, 0.9, 1.1, 1.0]), "alpha_n": np.full(n, 0.25),
             "eta_star": np.ones(n), "Z": np.full(n, 4.0), "Z_minus": np.ones(n), **columns}

    class Analysis:
        pass

    analysis = Analysis()
    analysis.table = table
    return dict(figures.FIGURES)["e_vs_p"](figures._Ctx({}, analysis))


def test_legend_markers_are_open_when_every_point_is_flagged():
    figure = _e_vs_p(flags=np.array(["not_converged"] * 4, dtype=object), used=np.zeros(4, bool))
    (legend,) = figure.legends
    handles = legend.legend_handles
    assert len(handles) == 3  # two sigma_c and "flagged (open)"
    assert all(h.get_markerfacecolor() == "none" for h in handles)
    assert figure.axes[0].get_ylabel() == "void ratio $e$"


def test_kept_unconverged_runs_have_their_own_style_named_in_the_legend():
    # As with --include-unconverged: the analysis uses them, but they are still moving.
    figure = _e_vs_p(converged=np.array([True, False, True, True]))
    (legend,) = figure.legends
    labels = [t.get_text() for t in legend.get_texts()]
    assert any(label.startswith("not converged") for label in labels)
    # one cross, over the unconverged run alone
    crosses = [c for c in figure.axes[0].collections if len(c.get_offsets()) == 1
               and c.get_offsets()[0][1] == 0.9]
    assert crosses
