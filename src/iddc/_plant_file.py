"""A run config's plant: a suite plant by name, or the user's own plant file.

A plant file is a Python module the config names (``plant: {file: my_plant.py}``); it
is imported only then, and its ``factory(**options)`` must return an
:class:`iddc.Plant`. Whatever goes wrong (the file is missing, its import raises or
exits, the factory is missing, fails or returns something else) is one
:class:`~iddc.ConfigError` naming the file and the key.
"""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

from ._errors import ConfigError

if TYPE_CHECKING:
    from .config import PlantSpec

__all__ = ["load_plant"]


def load_plant(spec: PlantSpec, base: Path | None) -> Any:
    """Build the plant a :class:`PlantSpec` names.

    A suite plant comes from :func:`iddc.benchmarks.make`. A user plant file is
    imported (only because the config names it) from ``base / file`` and its
    ``factory(**options)`` must return an :class:`iddc.Plant`.
    """
    from . import benchmarks
    from .plant import Plant

    if spec.name is not None:
        try:
            return benchmarks.make(spec.name, **spec.options)
        except ValueError as exc:
            raise ConfigError(f"plant: {exc}") from None
    assert spec.file is not None
    path = Path(spec.file)
    if not path.is_absolute() and base is not None:
        path = base / path
    if not path.is_file():
        raise ConfigError(f"plant.file: no such plant file: {path}")
    mod_name = f"iddc_user_plant_{abs(hash(str(path.resolve())))}"
    module_spec = importlib.util.spec_from_file_location(mod_name, path)
    if module_spec is None or module_spec.loader is None:
        raise ConfigError(f"plant.file: cannot import {path} as a Python module")
    module = importlib.util.module_from_spec(module_spec)
    sys.modules[mod_name] = module
    try:
        module_spec.loader.exec_module(module)
    except SystemExit as exc:  # a script's sys.exit() must not end iddc silently
        sys.modules.pop(mod_name, None)
        raise ConfigError(
            f"plant.file: importing {path} called sys.exit({exc.code!r}); a plant file "
            f"defines {spec.factory}() and must not exit (guard script code with "
            f"`if __name__ == '__main__':`)"
        ) from None
    except Exception as exc:
        sys.modules.pop(mod_name, None)
        raise ConfigError(
            f"plant.file: importing {path} raised {type(exc).__name__}: {exc}"
        ) from exc
    factory = getattr(module, spec.factory, None)
    if not callable(factory):
        found = sorted(
            n for n in vars(module) if callable(vars(module)[n]) and not n.startswith("_")
        )
        raise ConfigError(
            f"plant.factory: {path} has no function {spec.factory!r}; callables found: {found}"
        )
    try:
        plant = factory(**spec.options)
    except SystemExit as exc:
        raise ConfigError(
            f"plant.factory: {spec.factory}(**{spec.options!r}) in {path} called "
            f"sys.exit({exc.code!r}); a factory must return an iddc.Plant"
        ) from None
    except TypeError as exc:
        raise ConfigError(f"plant.options: {spec.factory}(**options) failed: {exc}") from exc
    except Exception as exc:  # the user's factory failed: one line naming it, no traceback
        raise ConfigError(
            f"plant.factory: {spec.factory}(**{spec.options!r}) in {path} raised "
            f"{type(exc).__name__}: {exc}"
        ) from exc
    if not isinstance(plant, Plant):
        raise ConfigError(
            f"plant.factory: {spec.factory}() in {path} returned {type(plant).__name__}; "
            f"expected an iddc.Plant"
        )
    return plant
