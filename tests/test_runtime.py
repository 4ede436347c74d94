"""Process-level set-up: XLA's CPU code generator chosen for compile time."""

import os
import subprocess
import sys

import pytest

import iddc
from iddc._runtime import FAST_COMPILE_FLAG, flag_verified

VERIFIED = flag_verified()


def _python(code: str, **env: str) -> list[str]:
    """Run ``code`` in a fresh interpreter (JAX's backend not started); its stdout lines."""
    base = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "IDDC_XLA_FLAGS")}
    out = subprocess.run([sys.executable, "-c", code], env={**base, **env},
                         capture_output=True, text=True, timeout=120)  # fmt: skip
    assert out.returncode == 0, out.stderr[-2000:]
    return out.stdout.splitlines()


def test_the_flag_is_added_before_the_backend_starts_and_xla_accepts_it() -> None:
    lines = _python(
        "import os, iddc, jax\n"
        "print(iddc.prefer_fast_compilation())\n"
        "print(os.environ.get('XLA_FLAGS', ''))\n"
        "print(float(jax.jit(lambda x: 2 * x)(1.5)))\n"  # XLA parses the flags here
        "print(iddc.prefer_fast_compilation())\n",
        XLA_FLAGS="--xla_cpu_enable_fast_min_max=false",
    )
    if not VERIFIED:  # another jaxlib: nothing is added (the flag may not exist there)
        assert lines == ["False", "--xla_cpu_enable_fast_min_max=false", "3.0", "False"]
        return
    # the user's own flags are kept; an unknown flag would have aborted the process
    assert lines == ["True", f"--xla_cpu_enable_fast_min_max=false {FAST_COMPILE_FLAG}",
                     "3.0", "True"]  # fmt: skip


def test_nothing_changes_once_the_backend_has_started() -> None:
    lines = _python(
        "import os, iddc, jax\n"
        "jax.numpy.zeros(1).block_until_ready()\n"
        "print(iddc.prefer_fast_compilation())\n"
        "print(repr(os.environ.get('XLA_FLAGS')))\n"
    )
    assert lines == ["False", "None"]


@pytest.mark.parametrize(
    ("env", "expected"),
    [
        ({"XLA_FLAGS": "--xla_cpu_use_fusion_emitters=true"}, False),  # the user's choice
        ({"XLA_FLAGS": FAST_COMPILE_FLAG}, True),  # already set: left as it is
        ({"IDDC_XLA_FLAGS": "off"}, False),  # switched off
    ],
)
def test_a_users_own_setting_wins(
    env: dict[str, str], expected: bool, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.delenv("XLA_FLAGS", raising=False)
    for key, value in env.items():
        monkeypatch.setenv(key, value)
    assert iddc.prefer_fast_compilation() is expected
    assert os.environ.get("XLA_FLAGS") == env.get("XLA_FLAGS")


def test_a_program_that_compiles_in_milliseconds_is_kept_and_loaded_by_the_next_process(
    tmp_path,
) -> None:
    """Small programs are cached too: a second process loads the program from the
    folder (JAX's cache-hit event) instead of compiling it again."""
    code = (
        "import jax, jax.numpy as jnp, iddc\n"
        f"assert iddc.use_compilation_cache({str(tmp_path / 'cache')!r}) is not None\n"
        "hits = []\n"
        "jax.monitoring.register_event_listener(lambda name, **kw: hits.append(name))\n"
        "print(float(jax.jit(lambda x: jnp.sin(x) * 3.25 + 1.5)(jnp.float32(0.5))))\n"
        "print(sum(h == '/jax/compilation_cache/cache_hits' for h in hits))\n"
    )
    first, second = _python(code), _python(code)
    assert first[0] == second[0]
    # every program the first process compiled (each in milliseconds) is in the folder,
    # and the second process loaded every one of them
    kept = len(list((tmp_path / "cache").glob("*-cache")))
    assert first[1] == "0" and int(second[1]) == kept >= 1, (first, second, kept)
