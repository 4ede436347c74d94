"""The noise-aware bias filter of IDDOTTC's ``compensation="kalman"``: equations
against hand-worked values, statistics against the filter's own theory, and the
closed loop removing a constant model error."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import iddc
from iddc import Graph, Plant
from iddc._errors import ParameterError
from iddc.control._estimator import estimator_init, estimator_update, steady_gain

pytestmark = pytest.mark.float64


def test_steady_gain_solves_the_scalar_riccati_equation():
    # λ = q / R = 2: s = (2 + √12) / 2 = 2.7320508, K = s / (1 + s) = 0.7320508
    assert float(steady_gain(jnp.asarray(2.0), jnp.asarray(1.0))) == pytest.approx(
        0.7320508075688772, rel=1e-12
    )
    for q, r in [(1e-4, 1e-2), (0.3, 0.05), (1.0, 1.0)]:
        k = float(steady_gain(jnp.asarray(q), jnp.asarray(r)))
        p_prior = k * r / (1 - k)  # K = P⁻ / (P⁻ + R)
        assert p_prior**2 - q * p_prior - q * r == pytest.approx(0.0, abs=1e-12)
    assert float(steady_gain(jnp.asarray(1.0), jnp.asarray(0.0))) == 1.0  # no noise
    assert float(steady_gain(jnp.asarray(0.0), jnp.asarray(1.0))) == 0.0  # no drift


def _run(z: np.ndarray, *, memory: float, prior=None, trend=False, relative=True, pred=False):
    z = jnp.asarray(z)
    ok = jnp.ones(z.shape[1:], bool)

    def body(est, zk):
        est = estimator_update(est, zk, ok, memory=jnp.asarray(memory), relative=relative)
        return est, (est.prediction if pred else est.d, est.gain)

    var = None if prior is None else jnp.full(z.shape[1:], prior)
    init = estimator_init(z[0], var, trend=trend, relative=relative)
    _, (d, gain) = jax.lax.scan(body, init, z)
    return np.asarray(d), np.asarray(gain)


def test_a_constant_bias_is_taken_exactly_without_noise():
    d, gain = _run(np.full((40, 3, 2), 0.37), memory=50.0)
    assert np.all(d == 0.37) and np.all(gain == 1.0)  # R̂ = 0: K = 1 from the first sample


def test_white_noise_on_a_drifting_bias_gives_near_optimal_error():
    """Bias random walk (q = 1e-4) seen through white noise (R = 1e-2), 20,000 steps
    of 8 independent rows: the bank picks a gain within a factor 2 of the Kalman gain
    K* = 0.095 of (q, R), and the bias error's variance is within 15 % of the optimal
    filter's posterior variance K* R."""
    rng = np.random.default_rng(0)
    q, r, steps, rows = 1e-4, 1e-2, 20_000, 8
    bias = np.cumsum(rng.normal(0, np.sqrt(q), (steps, rows, 1)), axis=0)
    z = bias + rng.normal(0, np.sqrt(r), (steps, rows, 1))
    d, gain = _run(z, memory=500.0)
    k_opt = float(steady_gain(jnp.asarray(q), jnp.asarray(r)))
    tail = slice(steps // 4, None)
    assert k_opt / 2 <= np.median(gain[tail]) <= 2 * k_opt
    err_var = np.var(d[tail] - bias[tail])
    assert k_opt * r <= err_var * 1.02 and err_var == pytest.approx(k_opt * r, rel=0.15)


def test_white_noise_on_a_constant_bias_is_averaged_by_the_slowest_gain():
    """Constant bias + white noise (σ unknown), a memory of 1,000 steps: the slowest
    bank member (K = 1/128) has the least innovation variance, and the bias error's
    variance is the fixed-gain filter's K R / (2 − K) (to 10 %)."""
    rng = np.random.default_rng(1)
    sigma, steps = 0.1, 40_000
    z = 0.5 + rng.normal(0, sigma, (steps, 4, 1))
    d, gain = _run(z, memory=1000.0)
    tail = slice(steps // 4, None)
    assert np.median(gain[tail]) == 1 / 128
    k = gain[tail].mean()
    assert np.var(d[tail]) == pytest.approx(k * sigma**2 / (2 - k), rel=0.1)
    assert abs(d[tail].mean() - 0.5) < 3 * sigma * np.sqrt(k / (2 - k))


def test_a_known_noise_variance_starts_the_filter_slow_and_data_speed_it_up():
    """With R₀ = 0.04 known, a residual that jumps to 1 is first trusted little (the
    slowest gains' innovation variances are the least), then, as the jump stays,
    ever more: the filter has the new bias to 1 % within twelve steps."""
    d, gain = _run(np.full((60, 2, 1), 1.0), memory=50.0, prior=0.04)
    assert gain[0, 0, 0] == pytest.approx(1 / 50)
    assert d[0, 0, 0] == pytest.approx(1 / 50)
    assert gain[3, 0, 0] >= 0.25 and abs(d[12, 0, 0] - 1.0) < 1e-2


def test_the_trend_members_predict_a_ramp_exactly_and_the_level_filter_lags_it():
    """z(k) = 0.3 + 0.01 k without noise: the local-level bank's best prediction of
    the next sample is the last one (K = 1), a lag of one step's drift, 0.01; with
    the trend members the chosen α–β filter predicts it exactly (the critically
    damped filter's steady error for a ramp is 0)."""
    z = 0.3 + 0.01 * np.arange(300.0)[:, None, None]
    p_level, gain = _run(z, memory=50.0, pred=True)
    assert gain[-1, 0, 0] == 1.0 and (z[-1] - p_level[-2]).item() == pytest.approx(0.01)
    p_trend, _ = _run(z, memory=50.0, trend=True, pred=True)
    assert abs((z[-1] - p_trend[-2]).item()) < 1e-12


def test_a_lost_sample_moves_the_trend_on_and_keeps_the_level_filter():
    """Samples 100–102 of the ramp lost: the trend filter's time update carries its
    level on by the slope, so the prediction after the gap is still exact; a level
    filter (no slope) keeps its estimate, as before."""
    z = 0.3 + 0.01 * np.arange(200.0)[:, None, None]
    ok = np.ones(z.shape, bool)
    ok[100:103] = False
    for trend in (True, False):
        est = estimator_init(jnp.asarray(z[0]), trend=trend)
        preds = []
        for zk, vk in zip(z, ok, strict=True):
            est = estimator_update(est, jnp.asarray(zk), jnp.asarray(vk), memory=jnp.asarray(50.0))
            preds.append(float(est.prediction[0, 0]))
        if trend:
            assert abs(preds[102] - z[103, 0, 0]) < 1e-12  # predicted across the gap
        else:
            assert preds[100] == preds[102] == preds[99]  # held


def test_with_trend_members_white_noise_still_chooses_the_slowest_level_gain():
    """Constant bias + white noise: every trend member's white-noise innovation
    variance is above the slow level members', so the bank with them chooses as
    the bank without them (K = 1/128 at a memory of 1,000)."""
    rng = np.random.default_rng(2)
    z = 0.5 + rng.normal(0, 0.1, (20_000, 4, 1))
    _, gain = _run(z, memory=1000.0, trend=True)
    assert np.median(gain[5000:]) == 1 / 128


def test_a_start_up_transient_does_not_hold_the_gain_down():
    """A decaying oscillation of amplitude 1 (the start of a closed loop), then a
    smooth signal 10⁴ times smaller: ranked by relative innovations the bank has
    K = 1 (the best predictor of a smooth signal) at the end of 300 steps; ranked by
    absolute ones (the MPC's statistics), the transient's tail in the 50-step mean
    still chooses the slowest gain and the prediction lags by ~100 times the
    signal."""
    k = np.arange(300.0)[:, None, None]
    z = np.exp(-k / 5) * np.cos(2.5 * k) + 1e-4 * np.sin(2 * np.pi * k / 40)
    d, gain = _run(z, memory=50.0, pred=True)
    assert np.all(gain[-50:] == 1.0)
    assert np.sqrt(np.mean((z[201:] - d[200:-1]) ** 2)) < 2e-5  # ≈ the one-step change
    d_abs, gain_abs = _run(z, memory=50.0, relative=False, pred=True)
    assert np.all(gain_abs[-50:] == 1 / 50)
    assert np.sqrt(np.mean((z[201:] - d_abs[200:-1]) ** 2)) > 1e-3


@functools.cache  # one plant object per offset: its compiled programs are shared
def _offset_plant(offset: float) -> Plant:
    return Plant.from_local(
        Graph.ring(4), lambda y, phi, u: 0.5 * y + 0.1 * phi.sum(1) + u + offset,
        n=1, m=1, u_bounds=(-3, 3), check=False,  # an offset at 0: not A2, on purpose
    )  # fmt: skip


@pytest.mark.parametrize("feedback", ["measured", "predicted"])
def test_the_closed_loop_removes_a_constant_model_error(feedback):
    """The model misses a constant 0.2 in every agent: the paper's law keeps a
    steady error, the Kalman compensation removes it (to rounding)."""
    model, plant = _offset_plant(0.0), _offset_plant(0.2)
    ref = iddc.reference.sine(120, 4, 1, amplitude=0.5, period=30.0)
    kal = iddc.IDDOTTC(model, c=-0.3, feedback=feedback, compensation="kalman",
                       dtype=jnp.float64)  # fmt: skip
    paper = iddc.IDDOTTC(model, c=-0.3, feedback=feedback, dtype=jnp.float64)
    e_kal = iddc.simulate(plant, kal, ref, 120).metrics(skip=60)["overall"]["steady_rmse"]
    e_paper = iddc.simulate(plant, paper, ref, 120).metrics(skip=60)["overall"]["steady_rmse"]
    assert e_paper > 1e-2
    assert e_kal < 1e-9


@pytest.mark.parametrize(
    ("kw", "match"),
    [
        ({"compensation": "kalmann"},
         r"compensation must be one of \[None, 'residual', 'kalman', 'trend'\]; got 'kalmann'"),
        ({"compensation": "kalman", "memory": 1.0},
         r"memory must be a real number in \(1, inf\); got 1\.0"),
        ({"compensation": "kalman", "noise_std": -0.1}, "noise_std must be None or finite"),
        ({"compensation": "kalman", "noise_std": [0.1, 0.2]}, r"one per agent \(4,\)"),
    ],
)
def test_bad_estimator_options_are_refused(kw, match):
    with pytest.raises(ParameterError, match=match):
        iddc.IDDOTTC(_offset_plant(0.0), **kw)


@functools.cache
def _sine_error_plant(a: float) -> Plant:
    return Plant.from_local(
        Graph.ring(4), lambda y, phi, u: 0.5 * y + 0.1 * phi.sum(1) + u + a * jnp.sin(y),
        n=1, m=1, u_bounds=(-3, 3), check=False,
    )  # fmt: skip


def test_the_trend_filter_follows_a_model_error_that_drifts_with_the_state():
    """The model misses 0.2 sin(y): along a sine reference the model error drifts
    smoothly. The trend filter predicts the drift, the level filter lags it; the
    steady RMSE is measured 0.0377 and 0.0133 (float64)."""
    model, plant = _sine_error_plant(0.0), _sine_error_plant(0.2)
    ref = iddc.reference.sine(200, 4, 1, amplitude=0.5, period=30.0)
    rmse = {}
    for comp in ("kalman", "trend"):
        ctrl = iddc.IDDOTTC(model, c=-0.3, feedback="measured", compensation=comp,
                            dtype=jnp.float64)  # fmt: skip
        rmse[comp] = iddc.simulate(plant, ctrl, ref, 200).metrics(skip=100)["overall"][
            "steady_rmse"
        ]
    assert rmse["trend"] < 0.5 * rmse["kalman"]


def test_with_lost_samples_the_trend_filter_stands_in_and_keeps_its_accuracy():
    """The same plant with 10 % of the measurements lost at random (seeded): each lost
    value is held and flagged by the runner, and the law uses its filtered estimate
    ỹ(k) in its place, so the steady RMSE stays that of the loop without losses
    (measured 0.0127 against 0.0133; with the held value as the regressor 0.0280)."""
    model, plant = _sine_error_plant(0.0), _sine_error_plant(0.2)
    ref = iddc.reference.sine(200, 4, 1, amplitude=0.5, period=30.0)
    lost = np.random.default_rng(3).random((201, 4)) < 0.1

    def fault(k, y):
        y = np.array(y, float)
        y[lost[k]] = np.nan
        return y

    ctrl = iddc.IDDOTTC(model, c=-0.3, feedback="measured", compensation="trend",
                        dtype=jnp.float64)  # fmt: skip
    clean = iddc.simulate(plant, ctrl, ref, 200).metrics(skip=100)["overall"]["steady_rmse"]
    traj = iddc.simulate(plant, ctrl, ref, 200, measurement_fault=fault)
    assert traj.ok and int(traj.held.sum()) == int(lost.sum())
    assert traj.metrics(skip=100)["overall"]["steady_rmse"] < 1.1 * clean

