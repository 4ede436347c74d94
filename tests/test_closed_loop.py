"""Closed loops with learned models on suite plants (excite -> fit -> control)."""

from __future__ import annotations

import numpy as np
import pytest
from _suite_models import suite_models

import iddc
from iddc import benchmarks

SEEDS = (0, 1, 2)
STEPS = 150


@pytest.fixture(scope="module", params=["ring4_siso", "coupled_mimo"])
def fitted(request, tmp_path_factory):
    """The default fit, ``iddc.fit(iddc.excite(plant, 3000, seed=seed), seed=seed)``, for
    each seed; fitted once per run and shared with ``test_beyond_paper``."""
    name = request.param
    return name, benchmarks.make(name), suite_models(tmp_path_factory, name, SEEDS)


def test_default_fit_reaches_five_percent_of_output_std(fitted):
    _, _, models = fitted
    for model in models.values():
        ratio = np.asarray(model.validation["one_step_ratio_overall"])
        assert np.all(ratio < 0.05), ratio


def test_iddottc_tracks_at_least_as_well_as_feedforward(fitted):
    name, plant, models = fitted
    info = benchmarks.info(name)
    ref = benchmarks.default_reference(name, STEPS)
    for seed, model in models.items():
        paper = iddc.simulate(plant, iddc.IDDOTTC(model, c=info.c), ref, STEPS, seed=seed)
        ff = iddc.simulate(plant, iddc.FeedForward(model), ref, STEPS, seed=seed)
        for traj in (paper, ff):
            assert traj.ok, traj.message
            assert np.all(np.isfinite(traj.Y)) and np.all(np.isfinite(traj.U))
        m_paper = paper.metrics()["overall"]["steady_rmse"]
        m_ff = ff.metrics()["overall"]["steady_rmse"]
        assert m_paper <= m_ff * 1.0 + 1e-9, (seed, m_paper, m_ff)
        # and it really tracks: the steady error is a small fraction of the reference
        # (what is left is the model-error bias of ALGORITHM.md §6)
        assert m_paper < 0.1 * np.sqrt(np.mean(ref**2))


def test_theorem2_monitor_on_learned_model(fitted):
    name, plant, models = fitted
    info = benchmarks.info(name)
    ref = benchmarks.default_reference(name, 60)
    ctrl = iddc.IDDOTTC(models[0], c=info.c, beta=0.5)
    traj = iddc.simulate(plant, ctrl, ref, 60)
    rep = iddc.theorem2_monitor(plant, traj, beta=0.5)
    assert 0.0 <= rep.fraction <= 1.0
    assert rep.reference_residual < 1e-6  # the default reference is reachable
    finite = np.isfinite(rep.delta_c)
    assert finite[:-1].all()  # δ_c is defined wherever Ĝ(k) exists
    # a model this accurate keeps δ_c well below the threshold most of the time
    assert np.nanmedian(rep.delta_c) < rep.threshold
