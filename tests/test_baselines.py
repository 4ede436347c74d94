"""Tests of the baseline controllers (docs/algorithm.md §7): equations against hand-worked
and analytic cases, closed-loop properties, the MFAC book example, input bounds,
parameter validation and jitting."""

from __future__ import annotations

import functools
import itertools
from typing import Any, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from _baseline_plants import (
    BiasedModel,
    linear_ring_plant,
    mimo_plant,
    nonlinear_ring_plant,
    tall_plant,
)

from iddc import Graph, Plant
from iddc._errors import ModelError, ParameterError, ShapeError
from iddc.control._base import Controller, Observation
from iddc.control.baselines import MFAC, MPC, PID, FeedForward, OneStepInverse, Oracle

pytestmark = pytest.mark.float64

# ------------------------------------------------------------------------ closed loop


class Run(NamedTuple):
    Y: np.ndarray  # (steps + 1, N, n)
    U: np.ndarray  # (steps, N, m)
    diagnostics: dict[str, np.ndarray]  # each (steps, N, ...)
    states: Any  # the controller states after each step, stacked (steps, ...)


def _loop(ctrl: Controller, plant: Plant, reference: jax.Array, Y0: jax.Array, steps: int) -> tuple:
    valid = jnp.ones(plant.n_agents, bool)

    def body(carry: tuple, k: jax.Array) -> tuple:
        state, Y = carry
        U, state = ctrl.step(state, Observation(k, Y, valid))
        Y_next = plant.step(Y, U).astype(Y.dtype)
        return (state, Y_next), (Y_next, U, ctrl.diagnostics(state), state)

    init = (ctrl.init(reference, Y0), Y0)
    _, (Ys, Us, diags, states) = jax.lax.scan(body, init, jnp.arange(steps))
    return jnp.concatenate([Y0[None], Ys]), Us, diags, states


# One compiled loop per (controller configuration, plant, shapes): the plant and the
# hyper-parameters are static, so equal controllers reuse the compiled code.
_jitted_loop = eqx.filter_jit(_loop)


def closed_loop(
    ctrl: Controller,
    plant: Plant,
    reference: Any,
    y0: Any,
    steps: int,
    dtype: Any = jnp.float64,
) -> Run:
    """A minimal runner: ``obs -> ctrl.step -> plant.step`` for k = 0..steps−1,
    noise-free, all measurements valid; init and the loop (a ``lax.scan``) are one
    jitted call, so this also checks that init and step trace.

    The session runs in 64-bit mode (conftest); ``dtype=jnp.float32`` exercises the
    controllers' float32 path (the plant may return float64: the controllers cast
    the measurement to the reference's dtype).
    """
    Ys, Us, diags, states = _jitted_loop(
        ctrl, plant, jnp.asarray(reference, dtype), jnp.asarray(y0, dtype), steps
    )
    diagnostics = {key: np.asarray(v) for key, v in diags.items()}
    return Run(np.asarray(Ys), np.asarray(Us), diagnostics, states)


def sinusoid_reference(steps: int, n_agents: int, n: int, amplitude: float = 0.3) -> np.ndarray:
    """(steps + 2, N, n) smooth reference, a different phase per agent and output."""
    k = np.arange(steps + 2)[:, None, None]
    phase = np.arange(n_agents)[None, :, None] + 0.5 * np.arange(n)[None, None, :]
    return amplitude * np.sin(0.07 * k + phase)


# ------------------------------------------------------------------------ feedforward


CHORD_A, CHORD_B, CHORD_G = 0.5, 0.3, np.array([0.8, 1.0, 1.2, 0.9])


@functools.cache
def chord_plant() -> Plant:
    """Linear plant on a ring with a chord: agent 0 has two neighbours (padding used)."""
    return linear_ring_plant(Graph.ring_with_chords(4), CHORD_A, CHORD_B, CHORD_G)


def test_feedforward_matches_analytic_inverse() -> None:
    plant = chord_plant()
    a, b, g = CHORD_A, CHORD_B, CHORD_G
    steps = 40
    ref = sinusoid_reference(steps, 4, 1)
    state = FeedForward(plant).init(jnp.asarray(ref), jnp.zeros((4, 1)))
    h = np.einsum("ij,kjn->kin", plant.graph.laplacian_weights, ref)  # h*(k), (T + 2, N, 1)
    u_star = (ref[1:] - a * ref[:-1] - b * h[:-1]) / g[None, :, None]
    assert state.reference_input.shape == (steps + 1, 4, 1)
    np.testing.assert_allclose(np.asarray(state.reference_input), u_star, atol=1e-5)
    np.testing.assert_allclose(np.asarray(state.cost), 0.0, atol=1e-12)
    # With an exact model and y(0) = y*(0), feed-forward alone tracks exactly.
    run = closed_loop(FeedForward(plant), plant, ref, ref[0], steps)
    np.testing.assert_allclose(run.Y, ref[: steps + 1], atol=1e-5)
    np.testing.assert_allclose(run.U, u_star[:steps], atol=1e-5)
    assert FeedForward(plant).name == "feedforward"


def test_feedforward_cannot_remove_an_initial_error() -> None:
    """Exact model, y(0) ≠ y*(0): the error obeys the open-loop error dynamics
    e(k+1) = (a I + b ΛA) e(k) and is never corrected by U = Û*."""
    plant = chord_plant()
    steps = 40
    ref = sinusoid_reference(steps, 4, 1)
    e0 = np.array([0.3, -0.2, 0.1, 0.25])[:, None]
    run = closed_loop(FeedForward(plant), plant, ref, ref[0] + e0, steps)
    M = CHORD_A * np.eye(4) + CHORD_B * plant.graph.laplacian_weights
    for k in (1, 5, 20):
        np.testing.assert_allclose(run.Y[k] - ref[k], np.linalg.matrix_power(M, k) @ e0,
                                   atol=1e-6)


# ------------------------------------------------------------- one-step inverse, oracle


def test_oracle_tracks_a_reachable_reference() -> None:
    for plant, n in ((nonlinear_ring_plant(), 1), (mimo_plant(), 2)):
        N = plant.n_agents
        steps = 30
        ref = sinusoid_reference(steps, N, n, amplitude=0.4)
        y0 = np.random.default_rng(0).uniform(-0.5, 0.5, (N, n))
        run = closed_loop(Oracle(plant), plant, ref, y0, steps)
        err = np.abs(run.Y - ref[: steps + 1])
        assert err[0].max() > 0.05  # it did start off the reference
        assert err[2:].max() < 1e-4
        assert not run.diagnostics["saturated"].any()
        assert Oracle(plant).name == "oracle"


def test_one_step_inverse_with_the_exact_model_is_the_oracle() -> None:
    plant = nonlinear_ring_plant()
    steps = 30  # as in test_oracle_tracks_a_reachable_reference: its Oracle loop is reused
    ref = sinusoid_reference(steps, 4, 1, amplitude=0.6)
    y0 = np.full((4, 1), 0.3)
    exact = closed_loop(OneStepInverse(plant), plant, ref, y0, steps)
    oracle = closed_loop(Oracle(plant), plant, ref, y0, steps)
    np.testing.assert_allclose(exact.U, oracle.U, atol=1e-6)
    np.testing.assert_allclose(exact.Y, oracle.Y, atol=1e-6)
    assert OneStepInverse(plant).name == "one_step"


def test_residual_compensation_removes_a_constant_model_offset() -> None:
    plant = linear_ring_plant(Graph.ring(3), a=0.6, b=0.2, g=1.0)
    bias = jnp.asarray([[0.1], [-0.05], [0.08]])
    model = BiasedModel(plant, bias)
    steps = 40
    ref = np.full((steps + 2, 3, 1), 0.3)
    y0 = np.zeros((3, 1))
    plain = closed_loop(OneStepInverse(model), plant, ref, y0, steps)
    comp = OneStepInverse(model, compensation="residual")
    fixed = closed_loop(comp, plant, ref, y0, steps)
    filtered = closed_loop(
        OneStepInverse(model, compensation="residual", residual_filter=0.5), plant, ref, y0, steps
    )
    # f̂ = f + c: the uncompensated inverse lands on y* − c, an error equal to the bias.
    np.testing.assert_allclose(plain.Y[5:] - 0.3, -np.broadcast_to(bias, (steps - 4, 3, 1)),
                               atol=1e-5)
    # The residual r = y − f̂(x) = −c is measured from step 1 and cancels the bias at step 2.
    assert np.abs(fixed.Y[2:] - 0.3).max() < 1e-5
    np.testing.assert_allclose(fixed.diagnostics["residual_norm"][-1], np.abs(bias[:, 0]),
                               atol=1e-5)
    # The filtered residual converges geometrically (pole 0.5): slower, same limit.
    assert np.abs(filtered.Y[2] - 0.3).max() > 1e-3
    assert np.abs(filtered.Y[-1] - 0.3).max() < 1e-5
    assert comp.name == "one_step+res"


# ---------------------------------------------------------------------------- MFAC


def book_reference(k: np.ndarray) -> np.ndarray:
    """The desired output of Hou & Jin (2013), Example 4.1 (MATLAB's round: half away
    from zero): a ±0.5 square wave of period 200, a two-tone sinusoid on (300, 700]."""
    k = np.asarray(k, float)
    square = 0.5 * (-1.0) ** np.floor(k / 100 + 0.5)
    wave = 0.5 * np.sin(k * np.pi / 100) + 0.3 * np.cos(k * np.pi / 50)
    return np.where((k > 300) & (k <= 700), wave, square)


@pytest.fixture(scope="module")
def book_runs() -> dict[float, tuple[Run, np.ndarray]]:
    """Example 4.1 of Hou & Jin, *Model Free Adaptive Control* (CRC 2013), CFDL-MFAC with
    η = 1, μ = 1, ρ = 0.6, φ̂(1) = 2, ε = 1e-5, compared for λ = 0.1 and λ = 2 over
    1000 steps (parameters as in the published MATLAB reproductions of the example).

    Differences from the book: our plants are first order in y, so the plant is the
    example's first sub-system ``y(k+1) = y(k)/(1 + y(k)²) + u(k)³`` for the whole run
    (the book switches to a third-order system at k = 500), with y(0) = 0.5. It runs
    as two uncoupled agents on a ring (the dynamics ignore φ); agent 1 tracks −y*.
    D_u = [−1.5, 1.5] is never reached (the book has no input bound).
    """

    def local(y: jax.Array, phi: jax.Array, u: jax.Array) -> jax.Array:
        return y / (1.0 + y**2) + u**3

    plant = Plant.from_local(Graph.ring(2), local, n=1, m=1, u_bounds=(-1.5, 1.5))
    steps = 1000
    r = book_reference(np.arange(steps + 2))
    ref = np.stack([r, -r], axis=1)[:, :, None]
    y0 = np.array([[0.5], [-0.5]])
    runs = {}
    for lam in (0.1, 2.0):
        ctrl = MFAC(plant, eta=1.0, mu=1.0, rho=0.6, lam=lam, phi0=2.0, eps=1e-5)
        runs[lam] = (closed_loop(ctrl, plant, ref, y0, steps), ref)
    return runs


@pytest.mark.parametrize("lam", [0.1, 2.0])
def test_mfac_book_example_4_1_square_wave(
    book_runs: dict[float, tuple[Run, np.ndarray]], lam: float
) -> None:
    """On each ±0.5 plateau the error enters the 1 % band (|e| < 0.005) within 30 steps
    of the switch and stays there until the next switch.

    Why this threshold: the law is incremental, u(k) = u(k−1) + ..., so a constant
    reference is tracked with zero steady error whenever the loop settles; the
    measured settling takes 16 (λ = 0.1) to 19 (λ = 2) steps, and 30 leaves margin.
    """
    run, ref = book_runs[lam]
    err = np.abs(run.Y - ref[: run.Y.shape[0]])[:, :, 0]  # (1001, 2)
    switches = [0, 50, 150, 250, 301, 700, 750, 850, 950, 1001]
    for start, end in itertools.pairwise(switches):
        if start == 301:  # the sinusoidal part, tested below
            continue
        assert err[start + 30 : end].max() < 5e-3, (start, end)
    assert np.all(np.abs(run.U) < 1.5)  # the box is not active: the book's unbounded case
    assert not run.diagnostics["saturated"].any()
    assert run.diagnostics["phi_min_diag"].min() > 0  # the PPD keeps the sign of φ̂(1)


def test_mfac_book_example_4_1_sinusoid(book_runs: dict[float, tuple[Run, np.ndarray]]) -> None:
    """On the sinusoid (300, 700] the tracking error stays bounded, |e| < 0.3 once the
    jump at k = 300 (0.78) has been absorbed (k ≥ 350), and a smaller λ tracks better.

    Why this threshold: y* moves by up to 0.5π/100 + 0.3·2π/50 ≈ 0.053 per step, and
    an incremental law lags a moving reference; the lag is largest where y* crosses 0,
    because there u ≈ 0 and the true PPD ∂f/∂u = 3u² vanishes. The measured maxima are
    0.18 (λ = 0.1) and 0.27 (λ = 2) against an amplitude of 0.8.
    """
    rms = {}
    for lam, (run, ref) in book_runs.items():
        err = (run.Y - ref[: run.Y.shape[0]])[350:701, :, 0]
        assert np.abs(err).max() < 0.3, lam
        rms[lam] = float(np.sqrt(np.mean(err**2)))
    assert rms[0.1] < rms[2.0]  # the book's point: λ trades speed for smoothness


def test_mfac_siso_equations_by_hand() -> None:
    eta, mu, rho, lam, phi0 = 0.8, 0.5, 0.6, 1.5, 2.0
    lo, hi = -np.ones((1, 1)), np.ones((1, 1))
    ctrl = MFAC(n=1, u_bounds=(lo, hi), eta=eta, mu=mu, rho=rho, lam=lam, phi0=phi0)
    ystar = np.array([0.0, 0.4, 0.5, 0.5])
    state = ctrl.init(jnp.asarray(ystar[:, None, None]), jnp.zeros((1, 1)))
    ok = jnp.ones(1, bool)
    # k = 0: Δu(−1) = 0, so φ̂(0) = φ̂(1) = phi0 (reset), u(−1) = 0.
    y0 = 0.1
    u0 = rho * phi0 * (ystar[1] - y0) / (lam + phi0**2)
    step = eqx.filter_jit(ctrl.step)
    u, state = step(state, Observation(jnp.asarray(0), jnp.full((1, 1), y0), ok))
    np.testing.assert_allclose(float(u[0, 0]), u0, rtol=1e-12)
    # k = 1: PPD update with Δy(1) = y1 − y0, Δu(0) = u0.
    y1 = 0.25
    phi1 = phi0 + eta * u0 * ((y1 - y0) - phi0 * u0) / (mu + u0**2)
    u1 = u0 + rho * phi1 * (ystar[2] - y1) / (lam + phi1**2)
    u, state = step(state, Observation(jnp.asarray(1), jnp.full((1, 1), y1), ok))
    np.testing.assert_allclose(float(state.phi[0, 0, 0]), phi1, rtol=1e-12)
    np.testing.assert_allclose(float(u[0, 0]), u1, rtol=1e-12)
    assert not bool(state.reset[0])
    # k = 2: the output moved hard against the input: the update flips the sign -> reset.
    du1 = u1 - u0
    y2 = y1 - 100.0 * float(np.sign(du1))
    assert phi1 + eta * du1 * ((y2 - y1) - phi1 * du1) / (mu + du1**2) < 0
    u, state = step(state, Observation(jnp.asarray(2), jnp.full((1, 1), y2), ok))
    assert float(state.phi[0, 0, 0]) == phi0 and bool(state.reset[0])
    # An invalid measurement holds the estimate.
    held = state.phi
    _, state = step(state, Observation(jnp.asarray(3), jnp.full((1, 1), 0.7), ~ok))
    np.testing.assert_array_equal(np.asarray(state.phi), np.asarray(held))


def test_mfac_mimo_tracks_a_constant_reference() -> None:
    plant = mimo_plant()
    steps = 200
    ref = np.broadcast_to(np.array([0.4, -0.3]), (steps + 2, 3, 2))
    run = closed_loop(MFAC(plant, phi0=0.8, lam=0.5), plant, ref, np.zeros((3, 2)), steps)
    err = np.abs(run.Y - ref[: steps + 1])
    assert err[0].max() > 0.2
    assert err[-20:].max() < 1e-3
    assert run.diagnostics["phi_norm"].shape == (steps, 3)
    assert np.all(np.isfinite(run.diagnostics["phi_norm"]))


# ----------------------------------------------------------------------------- PID


@pytest.mark.parametrize(("form", "kd"), [("positional", 0.0), ("positional", 0.05),
                                          ("velocity", 0.0)])
def test_pid_zero_steady_error_on_a_first_order_plant(form: str, kd: float) -> None:
    plant = linear_ring_plant(Graph.ring(3), a=0.6, b=0.1, g=1.0)
    steps = 120
    target = np.array([0.4, -0.2, 0.1])
    ref = np.broadcast_to(target[None, :, None], (steps + 2, 3, 1))
    run = closed_loop(PID(plant, kd=kd, form=form), plant, ref, np.zeros((3, 1)), steps)
    err = np.abs(run.Y - ref[: steps + 1])
    assert err[0].max() > 0.3
    assert err[-10:].max() < 1e-5


def test_pid_anti_windup_holds_the_integrator_while_saturated() -> None:
    plant = linear_ring_plant(Graph.ring(3), a=0.5, b=0.0, g=1.0, u_bounds=(-0.5, 0.5))
    steps = 120
    # y = 1.6 needs u = 0.8 > 0.5: unreachable for 60 steps, then 0.4 (u = 0.2).
    level = np.where(np.arange(steps + 2) < 60, 1.6, 0.4)
    ref = np.broadcast_to(level[:, None, None], (steps + 2, 3, 1))
    ctrl = PID(plant)  # kp = 0.5, ki = 0.3, kd = 0
    run = closed_loop(ctrl, plant, ref, np.zeros((3, 1)), steps)
    integral = np.asarray(run.states.integral)[:, :, 0]
    err = (ref[:steps] - run.Y[:steps])[:, :, 0]  # e(k) seen at step k
    sat = slice(5, 60)
    assert run.diagnostics["integrator_held"][sat].all()
    assert run.diagnostics["saturated"][sat].all()
    # Clamped: the unclipped output kp e + ki I sits on the bound, it is not wound up
    # (a free integrator would have summed e ≈ 0.6 per step to I ≈ 35).
    np.testing.assert_allclose(0.5 * err[sat] + 0.3 * integral[sat], 0.5, atol=1e-9)
    assert integral[:60].max() < 1.0
    # Without a wound-up integrator the loop recovers quickly after the step down.
    assert np.abs(run.Y[-30:] - 0.4).max() < 1e-3


def test_pid_tall_plant_controls_the_first_m_outputs() -> None:
    plant = tall_plant()
    steps = 100
    ref = np.zeros((steps + 2, 3, 2))
    ref[:, :, 0] = 0.3
    ref[:, :, 1] = 5.0  # not controlled, so irrelevant
    run = closed_loop(PID(plant), plant, ref, np.zeros((3, 2)), steps)
    assert np.abs(run.Y[-10:, :, 0] - 0.3).max() < 1e-4


# ------------------------------------------------------- bounds on every plant shape
# (jit, compile-once, determinism, diagnostics and state round trips of every
# registered kind: tests/test_conformance.py)


def controllers_for(plant: Plant) -> list[Controller]:
    """One of each code path (Oracle and the plain one-step inverse run the same code as
    the compensated one-step inverse and are exercised by the tests above)."""
    return [
        FeedForward(plant, iterations=10),
        OneStepInverse(plant, iterations=10, compensation="residual", residual_filter=0.3),
        MPC(plant, horizon=2, iterations=2),  # its other modes: tests/test_mpc.py
        MFAC(plant, lam=0.2, rho=1.0),
        PID(plant, kp=2.0, ki=1.0, kd=0.5),
        PID(plant, kp=2.0, ki=1.0, form="velocity"),
    ]


@pytest.mark.parametrize("make_plant", [nonlinear_ring_plant, mimo_plant, tall_plant])
def test_every_controller_keeps_inputs_in_the_box(make_plant: Any) -> None:
    plant = make_plant()
    N, n, m = plant.n_agents, plant.n, plant.m
    steps = 15
    # A reference far out of reach forces saturation in every controller.
    ref = 8.0 * np.sign(sinusoid_reference(steps, N, n, amplitude=1.0) + 1e-3)
    y0 = np.random.default_rng(1).uniform(-0.5, 0.5, (N, n))
    lo, hi = plant.u_lower, plant.u_upper
    for ctrl in controllers_for(plant):
        assert isinstance(ctrl.name, str) and ctrl.n_inputs == m
        run = closed_loop(ctrl, plant, ref, y0, steps, dtype=jnp.float32)
        assert run.U.shape == (steps, N, m) and run.U.dtype == np.float32
        assert np.all(np.isfinite(run.U)), ctrl.name
        assert np.all(run.U >= lo - 1e-7) and np.all(run.U <= hi + 1e-7), ctrl.name
        sat = run.diagnostics["saturated"]
        assert sat.shape == (steps, N) and sat.dtype == bool, ctrl.name
        assert sat.any(), ctrl.name
        for key, series in run.diagnostics.items():
            assert series.shape[:2] == (steps, N), (ctrl.name, key)


# ------------------------------------------------------------------------ validation


@functools.cache
def simple_plant() -> Plant:
    return linear_ring_plant(Graph.ring(3))


def _box() -> tuple[np.ndarray, np.ndarray]:
    return -np.ones((3, 1)), np.ones((3, 1))


BAD_PARAMETERS = [
    (lambda p: FeedForward(p, iterations=0), r"iterations must be an integer >= 1; got 0"),
    (lambda p: OneStepInverse(p, iterations=2.5), r"iterations must be an integer >= 1; got 2.5"),
    (lambda p: OneStepInverse(p, compensation="bias"),
     r"compensation must be one of \[None, 'residual'\]; got 'bias'"),
    (lambda p: OneStepInverse(p, compensation="residual", residual_filter=1.0),
     r"residual_filter must be a real number in \[0, 1\); got 1.0"),
    (lambda p: OneStepInverse(p, residual_filter=-0.1),
     r"residual_filter must be a real number in \[0, 1\); got -0.1"),
    (lambda p: Oracle(p, iterations=-3), r"iterations must be an integer >= 1; got -3"),
    (lambda p: MFAC(p, eta=0.0), r"eta must be a real number in \(0, 2\]; got 0.0"),
    (lambda p: MFAC(p, eta=2.5), r"eta must be a real number in \(0, 2\]; got 2.5"),
    (lambda p: MFAC(p, mu=0), r"mu must be a real number in \(0, inf\); got 0.0"),
    (lambda p: MFAC(p, rho=1.2), r"rho must be a real number in \(0, 1\]; got 1.2"),
    (lambda p: MFAC(p, lam=-1.0), r"lam must be a real number in \(0, inf\); got -1.0"),
    (lambda p: MFAC(p, eps=float("nan")), r"eps must be a finite real number"),
    (lambda p: MFAC(p, rho="big"), r"rho must be a real number in \(0, 1\]; got 'big'"),
    (lambda p: MFAC(p, phi0=0.0), r"phi0 needs non-zero diagonal elements"),
    (lambda p: MFAC(p, phi0=np.ones((2, 2))), r"phi0 must be a real scalar or an \(1, 1\)"),
    (lambda p: MFAC(p, phi0=0.5, diag_min=1.0), r"phi0's diagonal magnitudes must lie in"),
    (lambda p: MFAC(p, diag_min=0.5, diag_max=0.1), r"diag_max must be a real number in \(0.5"),
    (lambda p: MFAC(p, n=1), r"give either a plant-like object or n= and u_bounds=, not both"),
    (lambda p: MFAC(n=1), r"MFAC needs a plant-like object, or both n="),
    (lambda p: MFAC(n=0, u_bounds=_box()), r"MFAC: n must be an integer >= 1; got 0"),
    (lambda p: PID(p, kp=float("inf")), r"kp must be a finite real number"),
    (lambda p: PID(p, kp=0.0, ki=0.0, kd=0.0), r"at least one non-zero gain"),
    (lambda p: PID(p, form="parallel"),
     r"form must be one of \['positional', 'velocity'\]; got 'parallel'"),
    (lambda p: PID(u_bounds=_box()), r"PID needs a plant-like object, or both n="),
]


@pytest.mark.parametrize(("make", "message"), BAD_PARAMETERS)
def test_bad_hyper_parameters_raise_parameter_error(make: Any, message: str) -> None:
    plant = simple_plant()
    with pytest.raises(ParameterError, match=message):
        make(plant)


def test_bad_models_and_references() -> None:
    plant = simple_plant()
    with pytest.raises(ModelError, match="has no attribute 'graph'"):
        OneStepInverse(object())
    with pytest.raises(ModelError, match=r"MPC needs a model .* has no attribute 'graph'"):
        MPC(object())
    with pytest.raises(ModelError, match="u_lower"):
        MFAC(type("NoBox", (), {"n": 1})())
    with pytest.raises(ModelError, match="lower < upper"):
        PID(n=1, u_bounds=(np.ones((3, 1)), -np.ones((3, 1))))
    with pytest.raises(ParameterError, match="m <= n"):
        MFAC(n=1, u_bounds=(-np.ones((3, 2)), np.ones((3, 2))))
    for ctrl in (FeedForward(plant), OneStepInverse(plant), MPC(plant), MFAC(plant), PID(plant)):
        with pytest.raises(ShapeError, match=r"reference of shape \(T \+ 2, 3, 1\)"):
            ctrl.init(jnp.zeros((5, 4, 1)), jnp.zeros((3, 1)))
        with pytest.raises(ShapeError, match=r"y0 of shape \(3, 1\)"):
            ctrl.init(jnp.zeros((5, 3, 1)), jnp.zeros((3, 2)))
