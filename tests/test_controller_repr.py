"""Every controller's repr is one short line: class, label or name, scalar
hyper-parameters, a summary of its model; never arrays."""

from __future__ import annotations

from typing import Any

import pytest

import iddc
from iddc import benchmarks
from iddc.control._registry import CONTROLLERS, make_controller
from iddc.simulation import hyperparameters


@pytest.fixture(scope="module")
def ring4() -> dict[str, Any]:
    plant = benchmarks.make("ring4_siso")
    box = (plant.u_lower, plant.u_upper)
    model = iddc.Model.untrained(plant.graph, 1, 1, u_bounds=box, hidden=(64, 64), seed=0)
    return {"plant": plant, "model": model}


@pytest.mark.parametrize("kind", sorted(CONTROLLERS))
def test_the_repr_of_every_registered_controller_is_one_short_line_of_its_values(
    ring4, kind: str
) -> None:
    ctrl = make_controller(kind, model=ring4["model"], plant=ring4["plant"])
    text = repr(ctrl)
    # the longest, IDDOTTC's full list with a 64x64 model, is 336 characters
    assert "\n" not in text and len(text) < 360, text
    assert text.startswith(f"{type(ctrl).__name__}(") and text.endswith(")")
    assert "Array" not in text and "[" not in text and "f32" not in text  # never arrays
    values = hyperparameters(ctrl)
    assert values  # every controller has some
    for key, value in values.items():
        assert f"{key}={value!r}" in text, (key, text)
    if CONTROLLERS[kind][1]:  # built on the learned model: its one-line summary
        assert text.endswith("model=Model(N=4, n=1, m=1, hidden=(64, 64)))"), text


def test_iddottc_shows_its_label_first_and_per_agent_values_only_when_uniform(ring4) -> None:
    model = ring4["model"]
    text = repr(iddc.IDDOTTC.paper(model, label="paper", beta=0.7, c=-0.25, eps=2e-3))
    assert text.startswith("IDDOTTC(label='paper', beta=0.7, c=-0.25, eps=0.002, ")
    assert "compensation" not in text  # a mode that is off is left out
    plus = repr(iddc.IDDOTTC.plus(model, memory=25.0))
    assert "compensation='trend'" in plus and "memory=25.0" in plus and len(plus) < 380
    varying = repr(iddc.IDDOTTC(model, eps=[1e-3, 2e-3, 1e-3, 1e-3]))
    assert "eps=" not in varying and "c=-0.3" in varying
    exact = repr(iddc.IDDOTTC(ring4["plant"]))
    assert exact.endswith("model=Plant(name='ring4_siso', N=4, n=1, m=1))"), exact
    assert repr(iddc.PID(ring4["plant"], kp=0.25, form="velocity")) == (
        "PID(name='pid', n_agents=4, n=1, m=1, kp=0.25, ki=0.3, kd=0.0, form='velocity')"
    )
