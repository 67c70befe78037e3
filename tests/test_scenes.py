"""Scenes: the typed report, the per-scene defaults, discretize(), the exact series terms."""

import json

import numpy as np
import pytest
from helpers import API_KEYS, backend_compiles

import mfpm_jax as mf
from mfpm_jax.scenes import exact


@pytest.fixture(scope="module")
def kirsch_report():
    return mf.scenes.kirsch(n=300).run(timing=False)


def test_report_is_typed_and_reads_like_the_dict(kirsch_report):
    rep = kirsch_report
    assert isinstance(rep, mf.scenes.Report)
    d = json.loads(rep.to_json())
    assert list(d)[: len(API_KEYS)] == API_KEYS
    assert rep["errors"]["sif_error"] == rep.errors["sif_error"] == d["errors"]["sif_error"]
    assert "_disc" not in d and "_solution" not in d and rep.disc.n == rep.n_particles
    assert rep.timings["compile"] is None  # timing=False: one solve, no warm timing


def test_kirsch_hole_stress_max_is_the_hoop_error_on_the_hole(kirsch_report):
    rep, disc, sol = kirsch_report, kirsch_report.disc, kirsch_report.solution
    x = np.asarray(disc.points)
    hole = np.flatnonzero(np.isclose(np.hypot(x[:, 0], x[:, 1]), exact.KIRSCH["a"]))
    th = np.arctan2(x[hole, 1], x[hole, 0])
    S = np.asarray(sol.stress)[hole]
    hoop = (
        S[:, 0, 0] * np.sin(th) ** 2
        + S[:, 1, 1] * np.cos(th) ** 2
        - 2 * S[:, 0, 1] * (np.sin(th) * np.cos(th))
    )
    s0 = exact.KIRSCH["sigma0"]
    want = np.max(np.abs(hoop - s0 * (1 - 2 * np.cos(2 * th)))) / s0  # Kirsch on r = a
    assert rep.errors["hole_stress_max"] == pytest.approx(want, rel=1e-9)
    # the SIF sits at theta = 90 degrees, so the hoop error bounds the SIF error from above
    assert rep.errors["hole_stress_max"] >= rep.errors["sif_error"] * 3 - 1e-12


def test_scene_discretize_is_the_discretisation_run_uses(kirsch_report):
    scene = mf.scenes.kirsch(n=300)
    disc = scene.discretize()
    assert disc.k == kirsch_report.k and disc.order == kirsch_report.disc.order == 4
    assert scene.discretize(order=2).k == 21  # the scene's measured k at order 2
    assert disc.structure.weights == kirsch_report.weights == "kernel"
    np.testing.assert_array_equal(disc.neighbours, kirsch_report.disc.neighbours)
    assert scene.discretize(k=13, order=2).k == 13
    scores = scene.errors(kirsch_report.disc, kirsch_report.solution)  # what run() reported
    assert isinstance(scores, mf.scenes.Scores) and scores.errors == kirsch_report.errors
    ann = mf.scenes.annulus(n=200)  # every scene resolves its k per order the same way
    assert ann.options()["order"] == 4 and ann.options()["k"] is None  # order 4's stencils
    assert ann.options(order=2)["k"] == 13 and ann.options(order=3)["k"] is None
    assert ann.options(order=3, k=25)["k"] == 25
    assert mf.scenes.default_k("impulse_bar", jitter=0.2) == 13
    assert mf.scenes.default_k("impulse_bar") == 9


def test_bar_series_has_enough_terms_past_t_16():
    scene = mf.scenes.impulse_bar(n=60)
    x = np.linspace(0.0, 1.0, 11)[:, None] * np.array([1.0, 0.0]) + np.array([0.0, 0.1])
    for t in (3.0, 17.3, 40.1):
        full = exact.bar_stress_xx(x[:, 0], t, n_terms=60)
        np.testing.assert_allclose(np.asarray(scene.exact_stress(x, t))[:, 0, 0], full, atol=1e-12)
    assert exact.bar_n_terms(40.0) == 21 and exact.bar_n_terms(1.0) == 1
    # 8 terms are exact only up to t = 16: the check above would catch a fixed count
    assert np.abs(exact.bar_stress_xx(x[:, 0], 40.1, n_terms=8) - full).max() > 1.0


def test_rod_frequencies_are_those_of_the_scenes_own_particles():
    rep = mf.scenes.rod_1d(n=40, jitter=0.2, seed=3).run(timing=False)
    omega, ferr = mf.scenes.rod_frequencies(40, jitter=0.2, seed=3)
    np.testing.assert_allclose(rep.quantities["frequencies"], omega, rtol=1e-12)
    assert rep.errors["frequency_error"] == pytest.approx(ferr, rel=1e-12)
    # the uniform rod's differ, so the check above sees which particles were used
    assert np.abs(mf.scenes.rod_frequencies(40)[0] - omega).max() > 1e-5


@pytest.mark.parametrize("name", ["impulse_bar", "annulus"])
def test_running_a_dynamic_scene_again_compiles_nothing(name):
    # Each run() discretises afresh; the condensed operators, the leapfrog loop and the bar's
    # observer are kept per structure content, so the second run reuses their programs.
    scene = getattr(mf.scenes, name)(n=150)
    first = scene.run(t_end=0.5, timing=False)
    second, compiles = backend_compiles(lambda: scene.run(t_end=0.5, timing=False))
    assert compiles == 0
    assert second.errors == first.errors
