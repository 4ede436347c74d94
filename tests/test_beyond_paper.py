"""Beyond the paper (ALGORITHM.md §6): residual compensation, online adaptation, presets."""

from __future__ import annotations

import functools

import jax.numpy as jnp
import numpy as np
import pytest
from _suite_models import suite_models

import iddc
from iddc import Graph, Plant, benchmarks
from iddc._errors import ParameterError
from iddc.control.iddottc import IDDOTTC

pytestmark = pytest.mark.float64

GRAPH = Graph.ring_with_chords(4)
A = np.array([0.5, 0.6, 0.4, 0.55])
B = np.array([0.2, 0.1, 0.25, 0.15])
G = np.array([1.0, 0.8, 1.2, 0.9])
T = 80


@functools.cache  # one plant object per variant: its compiled programs are shared
def linear(gain_scale=1.0, name="linear") -> Plant:
    deg = jnp.asarray(GRAPH.in_degrees, float)

    def local(y, phi, u):
        h = phi.sum(1) / deg[:, None]
        return A[:, None] * y + B[:, None] * h + gain_scale * G[:, None] * u

    return Plant.from_local(GRAPH, local, n=1, m=1, u_bounds=(-5, 5), name=name, check=False)


@functools.cache
def biased_linear() -> Plant:
    """``linear()`` plus a constant offset 0.1 (f(0) = 0 aside)."""
    model = linear()
    return Plant.from_local(
        GRAPH, lambda y, phi, u: model.local(y, phi, u) + 0.1, n=1, m=1, u_bounds=(-5, 5),
        check=False,
    )  # fmt: skip


def reference() -> np.ndarray:
    k = np.arange(T + 2)[:, None, None]
    return 0.5 * np.sin(2 * np.pi * k / 30 + 0.7 * np.arange(4)[None, :, None])


def steady(traj, skip=40):
    return float(np.sqrt(np.mean(traj.error[skip:] ** 2)))


@pytest.mark.parametrize("feedback", ["measured", "predicted"])
def test_residual_compensation_removes_a_constant_model_bias_exactly(feedback, one_step_residual):
    model, plant = linear(), biased_linear()
    y0 = np.full((4, 1), 0.3)
    plain = iddc.simulate(
        plant, IDDOTTC(model, feedback=feedback, dtype=jnp.float64), reference(), T, y0=y0
    )
    comp = iddc.simulate(
        plant, IDDOTTC(model, feedback=feedback, compensation="residual", dtype=jnp.float64),
        reference(), T, y0=y0,
    )  # fmt: skip
    assert steady(plain) > 1e-2  # the paper's law keeps a bias
    assert steady(comp) < 1e-8  # compensation removes it
    assert steady(one_step_residual) < 1e-5


@pytest.fixture(scope="module")
def one_step_residual():
    """The one-step inverse with residual compensation on the biased plant (it has no
    ``feedback`` option: one loop for both cases of the test above)."""
    y0 = np.full((4, 1), 0.3)
    ctrl = iddc.OneStepInverse(linear(), compensation="residual")
    return iddc.simulate(biased_linear(), ctrl, reference(), T, y0=y0)


@pytest.fixture(scope="module")
def fitted():
    """A model fitted on ``linear()`` (shared by the adaptation tests)."""
    fitted_on = linear()
    data = iddc.excite(fitted_on, 1500, seed=0, amplitude=0.3)
    return iddc.fit(data, hidden=(16,), epochs=60, seed=0, quiet=True, dtype=jnp.float64)


def changed() -> Plant:
    """``linear()`` with its input gain 30 % higher (the adaptation tests' plant)."""
    return linear(gain_scale=1.3, name="gain+30%")


@pytest.fixture(scope="module")
def fixed(fitted):
    """The fitted model, not adapted, controlling ``changed()`` (both tests below)."""
    ctrl = IDDOTTC(fitted, feedback="measured", dtype=jnp.float64)
    return iddc.simulate(changed(), ctrl, reference(), T)


def test_rls_adaptation_recovers_a_changed_input_gain(fitted, fixed):
    model = fitted
    kw = {"feedback": "measured", "dtype": jnp.float64}
    adapt = iddc.simulate(changed(), IDDOTTC(model, adaptation="rls", forgetting=0.98, **kw),
                          reference(), T)  # fmt: skip
    # one-step prediction error |y(k) − ŷ(k)| of the model in use at step k
    pe_fixed = np.abs(fixed.Y[1:T] - fixed.diagnostics["y_hat"][1:T]).max(axis=(1, 2))
    pe_adapt = np.abs(adapt.Y[1:T] - adapt.diagnostics["y_hat"][1:T]).max(axis=(1, 2))
    assert pe_fixed[20:].mean() > 1e-2
    # within 25 steps the adapted model predicts the changed plant an order better
    assert pe_adapt[25:].max() < 0.1 * pe_fixed[25:].mean()
    assert steady(adapt) < 0.2 * steady(fixed)


def test_sgd_adaptation_runs_and_reduces_prediction_error(fitted, fixed):
    model = fitted
    kw = {"feedback": "measured", "dtype": jnp.float64}
    sgd = iddc.simulate(changed(), IDDOTTC(model, adaptation="sgd", adapt_rate=0.05, **kw),
                        reference(), T)  # fmt: skip
    assert sgd.ok and np.all(np.isfinite(sgd.Y))
    pe = lambda tr: np.abs(tr.Y[40:T] - tr.diagnostics["y_hat"][40:T]).mean()  # noqa: E731
    assert pe(sgd) < pe(fixed)


@pytest.mark.parametrize("name", ["ring4_siso", "coupled_mimo"])
def test_plus_beats_paper_on_suite_plants(name, tmp_path_factory):
    info = benchmarks.info(name)
    plant = benchmarks.make(name)
    ref = benchmarks.default_reference(name, 200)
    # the default fit, iddc.fit(iddc.excite(plant, 3000, seed=seed), seed=seed), once
    # per run and shared with test_closed_loop
    for seed, model in suite_models(tmp_path_factory, name, (0, 1)).items():
        paper = iddc.simulate(plant, IDDOTTC.paper(model, c=info.c), ref, 200, seed=seed)
        plus = iddc.simulate(plant, IDDOTTC.plus(model, c=info.c), ref, 200, seed=seed)
        m_paper = paper.metrics()["overall"]["steady_rmse"]
        m_plus = plus.metrics()["overall"]["steady_rmse"]
        # measured (seeds 0, 1): 0.16, 0.17 of paper on ring4_siso, 0.18, 0.17 on coupled_mimo
        assert plus.ok and m_plus < 0.6 * m_paper, (seed, m_plus, m_paper)


def test_presets_and_bad_options():
    plant = linear()
    paper = IDDOTTC.paper(plant)
    assert (paper.feedback, paper.norm, paper.compensation, paper.adaptation) == (
        "predicted", "global", None, None)  # fmt: skip
    plus = IDDOTTC.plus(plant)
    assert (plus.feedback, plus.compensation, plus.name) == ("measured", "trend", "plus")
    assert float(plus.memory) == 25.0 and float(plus.beta) == 3.0
    assert float(plus.noise_weight) == 8.0 and paper.noise_weight is None
    with pytest.raises(ParameterError, match="compensation must be"):
        IDDOTTC(plant, compensation="bias")
    with pytest.raises(ParameterError, match="residual_filter must"):
        IDDOTTC(plant, residual_filter=1.0)
    with pytest.raises(ParameterError, match=r"needs an iddc\.model\.Model"):
        IDDOTTC(plant, adaptation="rls")
    with pytest.raises(ParameterError, match="adaptation must be"):
        IDDOTTC(plant, adaptation="kalman")


def test_recovery_steps_counts_the_steps_back_to_twice_the_steady_error():
    from iddc.metrics import recovery_steps

    e = np.full((101, 2, 1), 0.01)
    e[60:75] = 0.5  # the plant changes at 60; the error is back at 75
    assert recovery_steps(e, 60, skip=10) == 15
    e[60:] = 0.5  # never back
    assert recovery_steps(e, 60, skip=10) is None
    e[60:] = 0.015  # at once (≤ 2× before)
    assert recovery_steps(e, 60, skip=10) == 0
