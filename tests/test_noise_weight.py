"""Noise-weighted feedback (beyond the paper): IDDOTTC's ``noise_weight``.

Each error's feedback column in B(k) is multiplied by ``min(1, κ K)``, K the gain the
bias filter chose for that output: checked against hand-worked columns, in the
scalar identity ``G = ω Ǧ + (1 − ω) f`` it is designed for, and in closed loop
(less noise in the output, and without noise nothing changes).
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pytest

import iddc
from iddc import IDDOTTC, Graph, benchmarks
from iddc._errors import ParameterError
from iddc.control.iddottc._gain import weight_by_confidence
from iddc.control.iddottc._state import Topology

pytestmark = pytest.mark.float64


def test_each_column_is_weighted_by_the_gain_of_the_output_it_feeds_back():
    graph = Graph.ring_with_chords(4, [(0, 2)])  # supports of sizes 2 and 3: padding
    top = Topology.of(graph, np.float64)
    n_agents, n, m = 4, 2, 3
    support, smask = np.asarray(graph.support_index), np.asarray(graph.support_mask)
    s = support.shape[1]
    rng = np.random.default_rng(0)
    b = rng.standard_normal((n_agents, s, m, n))
    k = np.array([[1.0, 0.5], [0.0625, 0.25], [0.03125, 1.0], [0.125, 0.015625]])
    kappa = 8.0
    got = np.asarray(weight_by_confidence(jnp.asarray(b), jnp.asarray(k), top, kappa))
    assert not smask.all()  # the graph has padding slots
    for i in range(n_agents):
        for slot in range(s):
            for col in range(n):
                if smask[i, slot]:
                    j = support[i, slot]
                    w = min(1.0, kappa * k[j, col])  # by hand: e.g. 8 × 1/32 = 1/4
                else:
                    w = 1.0  # padding untouched
                np.testing.assert_array_equal(got[i, slot, :, col], w * b[i, slot, :, col])
    # agent 2's output 0 has K = 1/32: its column is quartered in every row using it
    rows = [
        (i, sl) for i in range(n_agents) for sl in range(s) if smask[i, sl] and support[i, sl] == 2
    ]
    assert rows
    for i, sl in rows:
        np.testing.assert_allclose(got[i, sl, :, 0], 0.25 * b[i, sl, :, 0], rtol=0, atol=0)


def test_scalar_loop_moves_from_the_contraction_target_towards_the_open_loop():
    """One agent, one output: B = (Ǧ − f)/F_u (47); weighted by ω, the closed loop's
    G = f + F_u ω B = ω Ǧ + (1 − ω) f."""
    graph = Graph.ring_with_chords(3)
    top = Topology.of(graph, np.float64)
    f, f_u, g_check = 0.9, 2.0, 0.25
    b = np.zeros((3, graph.support_index.shape[1], 1, 1))
    b[:, 0, 0, 0] = (g_check - f) / f_u
    for k_filter in (1.0, 0.0625, 0.03125):
        omega = min(1.0, 8.0 * k_filter)
        gain_k = jnp.full((3, 1), k_filter)
        bw = np.asarray(weight_by_confidence(jnp.asarray(b), gain_k, top, 8.0))
        g = f + f_u * bw[0, 0, 0, 0]
        np.testing.assert_allclose(g, omega * g_check + (1 - omega) * f, rtol=1e-14)
    # no noise (K = 1): the paper's target itself
    bw = np.asarray(weight_by_confidence(jnp.asarray(b), jnp.ones((3, 1)), top, 8.0))
    assert f + f_u * bw[0, 0, 0, 0] == pytest.approx(g_check, rel=1e-14)


def test_closed_loop_takes_in_less_noise_and_is_unchanged_without_noise():
    """The exact model (the plant itself), so the one-step model error is the noise:
    the filter's gain falls and plus (κ = 8) passes less of it to the output than
    the same law unweighted."""
    ref = benchmarks.default_reference("ring4_siso", 200)
    model = benchmarks.make("ring4_siso")
    quiet = benchmarks.make("ring4_siso")
    plain = iddc.simulate(quiet, IDDOTTC.plus(model, noise_weight=None), ref, 200, seed=0)
    weighted = iddc.simulate(quiet, IDDOTTC.plus(model), ref, 200, seed=0)
    # without noise the filter's gain stays at 1 and nothing changes
    np.testing.assert_array_equal(weighted.U, plain.U)
    noisy = benchmarks.make("ring4_siso", noise_std=0.02)
    plain = iddc.simulate(noisy, IDDOTTC.plus(model, noise_weight=None), ref, 200, seed=0)
    weighted = iddc.simulate(noisy, IDDOTTC.plus(model), ref, 200, seed=0)
    e_plain = plain.metrics()["overall"]["steady_rmse"]
    e_weighted = weighted.metrics()["overall"]["steady_rmse"]
    # measured (seed 0): 0.0057 against 0.0039
    assert weighted.ok and e_weighted < 0.8 * e_plain, (e_weighted, e_plain)
    # the feedback columns really were weighted: the gain norm fell
    g_plain = plain.diagnostics["gain_norm"][50:].mean()
    g_weighted = weighted.diagnostics["gain_norm"][50:].mean()
    assert g_weighted < 0.9 * g_plain, (g_weighted, g_plain)


def test_bad_noise_weight_is_refused_naming_the_value():
    plant = benchmarks.make("ring4_siso")
    with pytest.raises(
        ParameterError, match=r"noise_weight=8\.0 .*needs compensation='kalman' or 'trend'"
    ):
        IDDOTTC(plant, noise_weight=8.0)
    with pytest.raises(
        ParameterError, match=r"noise_weight must be None or a real number in \(0, inf\); got 0\.0"
    ):
        IDDOTTC(plant, compensation="trend", noise_weight=0.0)
    with pytest.raises(ParameterError, match=r"noise_weight must be .*got 'high'"):
        IDDOTTC(plant, compensation="kalman", noise_weight="high")


def test_each_agent_weights_its_neighbours_from_its_own_data():
    """The weighting stays decentralised: agent i's step (``iddc deploy``'s, its
    neighbours' models replaced by the predictions they send) gives row i of the
    batched input and gain, with the weights below 1 (a noisy loop)."""
    import equinox as eqx

    from iddc.control._base import Observation
    from iddc.deploy._step import agent_step, own_prediction

    plant = benchmarks.make("ring4_siso")
    steps = 40
    ref = jnp.asarray(benchmarks.default_reference("ring4_siso", steps))
    ctrl = IDDOTTC.plus(plant, norm="local", dtype="float64")
    rng = np.random.default_rng(0)
    y = np.asarray(plant.y0, float)
    state = ctrl.init(ref, jnp.asarray(y))
    step = eqx.filter_jit(lambda c, s, o: c.step(s, o))
    checked = 0
    for k in range(steps):
        measured = y + 0.02 * rng.standard_normal(y.shape)
        obs = Observation(jnp.asarray(k, jnp.int32), jnp.asarray(measured), jnp.ones(4, bool))
        u, new = step(ctrl, state, obs)
        if k >= 25 and k % 5 == 0:
            assert float(jnp.min(8.0 * new.estimator.gain)) < 1.0  # weights below 1
            heard = own_prediction(ctrl, state, obs.y)  # what each agent sends
            for i in range(4):
                own = jnp.asarray(np.eye(4, dtype=bool)[i])
                ua, sa, _ = agent_step(ctrl, state, obs, own, heard)
                np.testing.assert_allclose(np.asarray(ua)[i], np.asarray(u)[i], rtol=0, atol=1e-12)
                np.testing.assert_allclose(
                    np.asarray(sa.b_prev)[i], np.asarray(new.b_prev)[i], rtol=0, atol=1e-12
                )
                checked += 1
        y = np.asarray(plant.step(jnp.asarray(y), u))
        state = new
    assert checked == 12
