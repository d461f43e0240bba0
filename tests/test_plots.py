"""Figures of a run and of a study cope with diverged runs (NaN tails), build without pyplot,
and show what they claim (the object path on top, the true torque peak)."""

import subprocess
import sys

import numpy as np
import pytest

import jaxvs
from jaxvs.plots import paper as plots, studies as study_plots
from jaxvs.sim.closed_loop import State

N = 41  # samples at 0, 0.05, ..., 2 s


def fake_rollout(n_finite, *, t_fail=None, max_tau=250.0, runs=None, estimate=True):
    """A Rollout with NumPy leaves: smooth data for the first ``n_finite`` samples, NaN after
    (as :func:`jaxvs.simulate` leaves a run that failed). ``runs``: a leading run axis;
    ``estimate=False``: a law without a parameter estimate (no state, theta_hat (T, 0))."""
    t = np.linspace(0.0, 2.0, N)
    alive = np.arange(N) < n_finite

    def col(*parts):
        a = np.stack(parts, -1).astype(np.float64)
        a[~alive] = np.nan
        return a

    s, c = np.sin(t), np.cos(t)
    theta_hat = (col(*[(1 + 0.1 * k) * (1 + 0.05 * s) for k in range(7)]) if estimate
                 else np.zeros((N, 0)))
    fields = dict(
        t=t, q=col(0.5 + 0.1 * s, 0.8 + 0.1 * c), dq=col(0.1 * c, -0.1 * s),
        theta_hat=theta_hat, controller=jaxvs.AdaptiveState(theta_hat) if estimate else (),
        xi=col(100 * c, 50 * s), xi_err=col(-100 * np.exp(-t) * c, 30 * np.exp(-t) * s),
        xi_o=col(0 * t, 0 * t), ee=col(0.6 + 0.2 * c, -0.45 + 0.2 * s),
        target=col(0.6 + 0.2 * c, -0.45 + 0.2 * s), tau=col(100 * c, 20 * s),
        clearance=col(0.1 + 0.05 * c)[:, 0], z=col(0.6 + 0.2 * c, -0.45 + 0.2 * s),
        dz=col(-0.2 * s, 0.2 * c), dxi_o=col(0 * t, 0 * t))
    final = State(q=np.zeros(2), dq=np.zeros(2),
                  controller=jaxvs.AdaptiveState(np.ones(7)) if estimate else (),
                  z=np.zeros(2), dz=np.zeros(2), xi_o=np.zeros(2), dxi_o=np.zeros(2))
    metrics = jaxvs.Metrics(ise=1.0, effort=1.0, zone_penalty=0.0, max_err=1.0,
                            min_clearance=0.05, max_tau=max_tau, param_error=0.2,
                            status=0 if t_fail is None else 2,
                            t_fail=np.inf if t_fail is None else t_fail)
    ro = jaxvs.Rollout(final=final, metrics=metrics, **fields)
    if runs:
        import jax

        ro = jax.tree_util.tree_map(lambda a: np.stack([np.asarray(a)] * runs), ro)
    return ro


@pytest.mark.slow
@pytest.mark.parametrize("n_finite,t_fail", [(N, None), (12, 0.57), (1, 0.02), (0, 0.0)])
def test_run_figures_with_nan_tails(tmp_path, n_finite, t_fail):
    ro, sc = fake_rollout(n_finite, t_fail=t_fail), jaxvs.Scenario()
    paths = plots.paper_figures(ro, sc, tmp_path)
    assert [p.name for p in paths] == ["fig2_path.png", "fig3_image_error.png",
                                       "fig4_parameters.png", "fig5_parameters.png",
                                       "torques.png"]
    for p in paths:
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    ax = plots.plot_image_error(ro)
    assert np.all(np.isfinite(ax.get_ylim())) and ax.get_xlim() == (0.0, 2.0)
    labels = ax.get_legend_handles_labels()[1]
    assert any("diverged" in s for s in labels) == (t_fail is not None)


def test_run_figures_of_a_law_without_an_estimate(tmp_path):
    """A law with no parameter estimate (Rollout.theta_hat of shape (T, 0)) gets the path,
    image-error and torque figures, no parameter figures."""
    paths = plots.paper_figures(fake_rollout(N, estimate=False), jaxvs.Scenario(), tmp_path)
    assert [p.name for p in paths] == ["fig2_path.png", "fig3_image_error.png", "torques.png"]


def test_path_figure_shows_object_obstacle_and_start():
    ax = plots.plot_path(fake_rollout(N), jaxvs.Scenario())
    handles, labels = ax.get_legend_handles_labels()
    assert any(s.startswith("start") for s in labels)
    assert any(s.startswith("obstacle") for s in labels)
    assert any(s.startswith("r-zone") for s in labels)
    by = dict(zip(labels, handles))
    # The object path is drawn above the (wider, translucent) end-effector line.
    assert by["object path"].get_zorder() > by["end effector"].get_zorder()
    assert by["end effector"].get_alpha() < 1


def test_path_figure_draws_a_wall_as_a_line():
    """A wall (a jaxvs.Wall) is a straight line along the wall direction, with its r-zone
    strip; the object path and the start are in the legend too."""
    sc = jaxvs.wall_scenario()
    ro = fake_rollout(N)
    ax = plots.plot_path(ro, sc)
    handles, labels = ax.get_legend_handles_labels()
    by = dict(zip(labels, handles))
    assert {"wall", "object path", "end effector", "start (end effector)"} <= set(labels)
    assert any(s.startswith("r-zone") for s in labels)
    assert not any(s.startswith("obstacle") for s in labels)
    xy = by["wall"].get_xydata()
    np.testing.assert_allclose(xy[:, 1], -0.53)  # horizontal, through the wall's centre
    x = np.asarray(ro.ee)[:, 0]
    assert xy[:, 0].min() < x.min() - 0.05 and xy[:, 0].max() > x.max() + 0.05  # spans them
    (x0, x1), (y0, y1) = ax.get_xlim(), ax.get_ylim()
    assert y0 < -0.53 and y1 - y0 >= 0.5 * (x1 - x0)  # not squashed into a strip


def test_torque_figure_marks_the_true_peak():
    ro = fake_rollout(N, max_tau=321.0)  # above every saved sample (100 N m)
    ax = plots.plot_torques(ro)
    levels = {round(float(ln.get_ydata()[0]), 6) for ln in ax.get_lines()
              if len(set(np.asarray(ln.get_ydata(), float))) == 1}
    assert {321.0, -321.0} <= levels
    assert ax.get_ylim()[1] >= 321.0
    assert any("321.0" in s for s in ax.get_legend_handles_labels()[1])


def test_study_figures_with_diverged_runs():
    nominal, worst = fake_rollout(N, runs=1), fake_rollout(5, t_fail=0.22, runs=2)
    study_plots.worst_runs_figure(nominal, worst, ["a", "b"], obstacle=(np.array([0.67, -0.6]),
                                                                       0.1))
    # the old alias of worst_runs_figure (it clashed with jaxvs.studies.worst_runs) is gone,
    # as is jaxvs.study_plots (jaxvs.plots.studies)
    assert not hasattr(study_plots, "worst_runs") and not hasattr(jaxvs, "study_plots")
    metrics = {"status": np.array([0, 2, 0, 0]), "obstacle_r": np.full(4, 0.1),
               **{k: np.array([1.0, np.nan, np.inf, 2.0]) for k in study_plots.ECDF_METRICS}}
    nominal_m = {k: np.nan for k in study_plots.ECDF_METRICS}  # a diverged nominal run
    study_plots.metric_ecdfs(metrics, nominal_m)
    study_plots.metric_histograms(metrics, nominal_m)
    all_bad = {**metrics, "status": np.full(4, 2)}
    study_plots.metric_ecdfs(all_bad)
    study_plots.metric_histograms(all_bad)
    table = {"a": np.array([1.0, 2.0]), "b": np.array([np.nan, np.nan]),
             "mean_ise": np.array([np.nan, np.nan]), "frac_diverged": np.ones(2),
             "frac_zone_entered": np.zeros(2), "mean_max_err": np.full(2, np.nan),
             "worst_min_clearance": np.full(2, np.nan), "mean_max_tau": np.full(2, np.nan)}
    study_plots.grid_lines(table, ["a", "b"])


def test_import_leaves_matplotlib_alone():
    """Importing jaxvs (and its plot modules) selects no backend and loads no pyplot."""
    code = ("import sys, jaxvs, jaxvs.plots.paper, jaxvs.plots.studies; "
            "print('matplotlib.pyplot' in sys.modules, 'matplotlib' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True, timeout=120).stdout.split()
    assert out == ["False", "False"]
