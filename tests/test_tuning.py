"""iddc.tune: the seeded search that makes the peers fair."""

from __future__ import annotations

import pytest

import iddc
from iddc import benchmarks
from iddc._errors import ParameterError
from iddc.tuning import CHOICES, SPACES, TUNING_SEED


@pytest.fixture(scope="module")
def ring():
    plant = benchmarks.make("ring4_siso", noise_std=0.016)  # 1 % of the reference range
    return plant, benchmarks.default_reference("ring4_siso", 150)


def test_tuned_mfac_beats_its_defaults_and_the_search_is_reproducible(ring):
    plant, ref = ring
    res = iddc.tune("mfac", plant, ref, trials=12)
    assert res.seed == TUNING_SEED and res.kind == "mfac" and len(res.trials) == 12
    assert res.trials[0][0] == {} and res.trials[0][1] == res.default  # defaults first
    assert res.score < 0.7 * res.default  # MFAC's textbook defaults are far from tuned
    for name, (lo, hi, _) in SPACES["mfac"].items():
        assert lo <= res.best[name] <= hi
    again = iddc.tune("mfac", plant, ref, trials=12)
    assert again.best == res.best and again.score == res.score
    # the tuned values work on an evaluation seed too
    tuned = iddc.simulate(plant, iddc.MFAC(plant, **res.best), ref, 150, seed=0)
    default = iddc.simulate(plant, iddc.MFAC(plant), ref, 150, seed=0)
    assert tuned.metrics()["overall"]["steady_rmse"] < default.metrics()["overall"]["steady_rmse"]


def test_the_trials_do_not_depend_on_the_threads_that_run_them(ring):
    plant, ref = ring
    one = iddc.tune("pid", plant, ref, trials=7, workers=1)
    two = iddc.tune("pid", plant, ref, trials=7, workers=2)
    assert one.trials == two.trials and one.best == two.best  # options and scores, in order
    assert len({score for _, score in two.trials}) == 7  # seven different closed loops


def test_a_stateful_host_plant_is_never_stepped_from_two_threads():
    """A black-box plant (a device, a simulator with state) gets its trials one after
    the other, whatever ``workers`` says: no two steps ever overlap."""
    import threading
    import time

    import numpy as np

    inside, overlaps = [0], []
    lock = threading.Lock()

    def step(Y, U):
        with lock:
            inside[0] += 1
            overlaps.append(inside[0])
        time.sleep(2e-4)  # long enough for another thread to come in, were there one
        with lock:
            inside[0] -= 1
        return 0.5 * np.tanh(Y) + 0.8 * U

    plant = iddc.Plant.from_numpy(iddc.Graph.ring(3), 1, 1, step, u_bounds=(-1, 1))
    ref = np.full((32, 3, 1), 0.2)
    res = iddc.tune("pid", plant, ref, trials=4, workers=2)
    assert len(res.trials) == 4 and len(overlaps) >= 4 * 30
    assert max(overlaps) == 1


def test_several_tuning_seeds_score_the_mean_of_their_closed_loops(ring):
    plant, ref = ring
    res = iddc.tune("pid", plant, ref, trials=3, seeds=2, workers=1)
    one = iddc.tune("pid", plant, ref, trials=3, workers=1)
    assert [o for o, _ in res.trials] == [o for o, _ in one.trials]  # the same points
    for options, score in res.trials:
        by_hand = [iddc.simulate(plant, iddc.PID(plant, **options), ref, 150, seed=s)
                   .metrics()["overall"]["steady_rmse"] for s in (TUNING_SEED, TUNING_SEED + 1)]
        assert score == pytest.approx(sum(by_hand) / 2, rel=1e-12)
    assert res.to_dict()["seeds"] == 2 and res.seeds == 2


def test_fixed_options_stay_and_the_result_is_json_ready(ring):
    plant, ref = ring
    res = iddc.tune("pid", plant, ref, trials=6, base={"kd": 0.0}, fixed={"kd"})
    assert all(opts["kd"] == 0.0 for opts, _ in res.trials)
    d = res.to_dict()
    assert d["best"] == res.best and len(d["trials"]) == 6


def test_structural_choices_are_drawn_and_candidates_tried_as_given(ring):
    """The MPC's estimator is drawn from its choices (each value its own program); a
    candidate is tried as it is, right after the defaults, and scored as the same
    closed loop run by hand on the tuning seed; a fixed choice stays."""
    plant, ref = ring
    cand = {"estimator": "residual", "r_du": 0.0, "bias_filter": 0.3}
    res = iddc.tune("mpc", plant, ref, model=plant, base={"horizon": 1}, trials=6,
                    candidates=[cand])  # fmt: skip
    assert len(res.trials) == 7 and res.trials[1][0] == {"horizon": 1, **cand}
    assert {opts["estimator"] for opts, _ in res.trials[2:]} == set(CHOICES["mpc"]["estimator"])
    by_hand = iddc.simulate(plant, iddc.MPC(plant, horizon=1, **cand), ref, 150, seed=TUNING_SEED)
    assert res.trials[1][1] == by_hand.metrics()["overall"]["steady_rmse"]
    held = iddc.tune("mpc", plant, ref, model=plant, base={"horizon": 1, "estimator": "kalman"},
                     fixed={"estimator"}, trials=3)  # fmt: skip
    assert all(opts["estimator"] == "kalman" for opts, _ in held.trials)


@pytest.mark.parametrize(
    ("args", "kw", "match"),
    [
        (("lqr",), {}, "cannot tune controller kind 'lqr'"),
        (("mfac",), {"trials": 0}, "trials must be an integer >= 1"),
        (("mfac",), {"workers": 0}, "workers must be an integer >= 1"),
        (("mfac",), {"seeds": 0}, "seeds must be an integer >= 1"),
        (("one_step",), {}, "needs the learned model"),
        (("mfac",), {"candidates": [0.3]}, r"candidates must be dicts of options; got 0.3"),
        (("mfac",), {"candidates": {"rho": 0.5}}, r"candidates must be a list of option dicts"),
    ],
)
def test_bad_tuning_requests_are_refused(ring, args, kw, match):
    plant, ref = ring
    with pytest.raises(ParameterError, match=match):
        iddc.tune(*args, plant, ref, **kw)


def test_the_benchmark_tunes_the_peers_and_records_what_they_ran_with():
    from iddc.bench import control_quality

    res = control_quality(plants=["ring4_siso"], controllers=["mfac", "pid"], seeds=1,
                          steps=60, data_steps=300, epochs=1, tune=True, tune_trials=4)  # fmt: skip
    by = {c["controller"]: c for c in res["cells"]}
    plant = benchmarks.make("ring4_siso")
    ref = benchmarks.default_reference("ring4_siso", 60)
    assert by["mfac"]["options"] == iddc.tune("mfac", plant, ref, trials=4).best
    assert by["pid"]["options"] == iddc.tune("pid", plant, ref, trials=4).best
    assert res["config"]["tune"] is True
