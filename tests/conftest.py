"""Test configuration.

JAX's 64-bit mode is switched on for the whole test session so that equation-level
checks can use float64 (to 1e-6 and below). Library code never relies on it: every
array iddc creates takes its dtype from the model or controller (float32 by default),
and float32 paths are tested by asking for float32 explicitly.
"""

import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")

import jax
import pytest

jax.config.update("jax_enable_x64", True)

# Hypothesis profiles for tests/test_fuzz.py, chosen by the HYPOTHESIS_PROFILE
# environment variable: "ci" (the default; 30 examples per test, derandomised, so CI
# is reproducible) and "long" (2,000 examples per test, fresh random seeds), e.g.
#     HYPOTHESIS_PROFILE=long pytest tests/test_fuzz.py
# HYPOTHESIS_MAX_EXAMPLES=N overrides the chosen profile's number of examples.
from hypothesis import HealthCheck, settings  # noqa: E402

_SLOW_OK = [HealthCheck.too_slow, HealthCheck.data_too_large]
settings.register_profile(
    "ci", max_examples=30, deadline=None, derandomize=True, database=None,
    suppress_health_check=_SLOW_OK, print_blob=True,
)  # fmt: skip
settings.register_profile(
    "long", max_examples=2000, deadline=None, suppress_health_check=_SLOW_OK, print_blob=True
)
_profile = os.environ.get("HYPOTHESIS_PROFILE", "ci")
if os.environ.get("HYPOTHESIS_MAX_EXAMPLES"):  # e.g. a long profile cut to fit a time budget
    settings.register_profile(
        f"{_profile}-sized", parent=settings.get_profile(_profile),
        max_examples=int(os.environ["HYPOTHESIS_MAX_EXAMPLES"]),
    )  # fmt: skip
    _profile = f"{_profile}-sized"
settings.load_profile(_profile)


@pytest.fixture(autouse=True, scope="module")
def _free_compiled_programs():
    """Drop JAX's compiled programs after every test module. The whole suite compiles
    thousands of programs in one process; kept alive, their code mappings exhaust
    ``vm.max_map_count`` and XLA's compiler segfaults (seen at 86 % of the suite)."""
    yield
    jax.clear_caches()
