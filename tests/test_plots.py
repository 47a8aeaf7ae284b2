"""Figures: layout, plotted data equal to the log, styles, PNG output."""

from __future__ import annotations

import matplotlib.image as mpimg
import numpy as np
import pytest
from matplotlib.figure import Figure

from harness import plots
from harness.runner import RunLog


def _log(mode: str, scale: float = 1.0) -> RunLog:
    t = np.linspace(0.0, 4.0, 41)
    x = scale * np.column_stack([np.exp(-t), -np.exp(-t), 2 * np.exp(-t), np.zeros_like(t)])
    u = -x[:-1, [0, 2]]
    return RunLog(
        mode=mode,
        period=0.5,
        dt=0.1,
        duration=4.0,
        t_k=t[::5][:-1],
        x_k=x[::5][:-1],
        u_k=u[::5],
        solve_time=np.full(8, 1e-3),
        solve_status=np.array(["optimal"] * 8),
        fallback=np.array([""] * 8),
        deadline_missed=np.zeros(8, bool),
        t=t,
        x=x,
        u=u,
    )


def _visible(fig: Figure):
    return [ax for ax in fig.axes if ax.get_visible()]


def test_time_histories_layout_units_and_data() -> None:
    log = _log("ideal")
    fig = plots.plot_time_histories(log, title="run")
    axes = _visible(fig)
    assert len(axes) == 6  # 2x2 states + 2 inputs
    labels = [ax.get_ylabel() for ax in axes]
    assert labels == ["x1 [m]", "x2 [m/s]", "x3 [m]", "x4 [m/s]", "u1 [m/s$^2$]", "u2 [m/s$^2$]"]
    assert axes[-1].get_xlabel() == "t [s]" and axes[-2].get_xlabel() == "t [s]"
    line = axes[2].get_lines()[0]
    assert np.array_equal(line.get_xdata(), log.t) and np.array_equal(line.get_ydata(), log.x[:, 2])
    # inputs drawn as a zero-order hold: last value repeated to t_end
    u_line = axes[4].get_lines()[0]
    assert np.array_equal(u_line.get_ydata(), np.append(log.u[:, 0], log.u[-1, 0]))
    assert u_line.get_drawstyle() == "steps-post"
    assert axes[0].get_legend() is None  # a single run has no legend
    assert fig._suptitle.get_text() == "run"


def test_comparison_overlays_modes_with_distinct_styles() -> None:
    logs = {"unmodified": _log("unmodified", 1.0), "corrected": _log("corrected", 0.5)}
    fig = plots.plot_comparison(logs)
    ax = _visible(fig)[0]
    lines = ax.get_lines()[:2]
    assert [ln.get_label() for ln in lines] == ["unmodified", "corrected"]
    styles = {(ln.get_color(), ln.get_linestyle()) for ln in lines}
    assert len(styles) == 2
    assert np.array_equal(lines[1].get_ydata(), logs["corrected"].x[:, 0])
    legend = ax.get_legend()
    assert [t.get_text() for t in legend.get_texts()] == ["unmodified", "corrected"]
    custom = [plots.mode_style(f"m{i}", i) for i in range(6)]
    assert len({(s["color"], s["linestyle"]) for s in custom}) == 6


def test_phase_plot_axes_markers_and_ball() -> None:
    log = _log("corrected")
    fig = plots.plot_phase(log, r=0.5)
    ax = fig.axes[0]
    assert ax.get_xlabel() == "x1 [m]" and ax.get_ylabel() == "x3 [m]"
    traj = ax.get_lines()[0]
    assert np.array_equal(traj.get_xdata(), log.x[:, 0])
    assert np.array_equal(traj.get_ydata(), log.x[:, 2])
    circle = [ln for ln in ax.get_lines() if ln.get_label().startswith("$B_r$")][0]
    assert np.allclose(np.hypot(circle.get_xdata(), circle.get_ydata()), 0.5, atol=1e-12)
    with pytest.raises(ValueError, match="two different state indices in 0..3, got 0, 0"):
        plots.plot_phase(log, i=0, j=0)


def test_norm_ball_plot() -> None:
    log = _log("ideal")
    r = 0.2
    fig = plots.plot_norm_ball(log, r)
    ax = fig.axes[0]
    assert ax.get_yscale() == "log"
    norm_line = ax.get_lines()[0]
    assert np.allclose(norm_line.get_ydata(), np.sqrt(6) * np.exp(-log.t), rtol=1e-14)
    # entry into B_r: sqrt(6) e^-t = 0.2 at t = ln(sqrt(6) / 0.2) = 2.505 s, marked by a line
    t_in = np.log(np.sqrt(6) / r)
    vlines = [ln for ln in ax.get_lines() if ln.get_linestyle() == ":"]
    assert len(vlines) == 1 and vlines[0].get_xdata()[0] == pytest.approx(t_in, abs=5e-3)
    hlines = [ln for ln in ax.get_lines() if ln.get_label() == "r = 0.2"]
    assert hlines and hlines[0].get_ydata()[0] == r
    assert plots.plot_norm_ball(log, r, log_scale=False).axes[0].get_yscale() == "linear"
    with pytest.raises(ValueError, match="radius r must be a positive number or None, got -1"):
        plots.plot_norm_ball(log, -1.0)


def test_run_figures_and_png_output(tmp_path) -> None:
    logs = {"unmodified": _log("unmodified"), "corrected": _log("corrected", 0.5)}
    figs = plots.run_figures(logs, r=0.3)
    assert set(figs) == {
        "time_histories_unmodified", "time_histories_corrected", "comparison", "phase", "norm",
    }  # fmt: skip
    path = plots.save_png(figs["comparison"], tmp_path / "comparison.png", dpi=50)
    image = mpimg.imread(path)
    w, h = figs["comparison"].get_size_inches() * 50
    assert image.shape[:2] == (round(h), round(w))
    assert image[..., :3].std() > 0.01  # not a blank canvas


def test_bad_inputs_are_rejected() -> None:
    with pytest.raises(ValueError, match="at least one RunLog"):
        plots.plot_time_histories({})
    with pytest.raises(TypeError, match="expected a RunLog or a mapping"):
        plots.plot_time_histories(np.zeros(3))
    with pytest.raises(ValueError, match="3 units given for 4 signals"):
        plots.plot_time_histories(_log("ideal"), state_units=("m", "m", "m"))
