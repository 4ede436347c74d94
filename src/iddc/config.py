"""Run configuration: a YAML file validated by pydantic models.

Every key is checked: unknown keys, wrong types and bad values are ConfigErrors naming
the file, the key's path (``controllers[1].beta``) and, where the YAML has one, its
line. A user's own plant comes from a Python file named in the config (``plant: {file:
my_plant.py, ...}``); nothing else is ever imported or evaluated from a config. Keys
left out take a suite plant's recommended settings, then the defaults.

Example (every key optional; the defaults are the built-in default run)::

    name: ring4              # default: the plant's name (ring4 for ring4_siso)
    seed: 0
    steps: 200
    plant: {name: ring4_siso, options: {noise_std: 0.0}}
    reference: {kind: default}
    data: {signal: aprbs, steps: 3000}
    model: {hidden: [64, 64], epochs: 200}   # lags: [2, 2] for agents of order 2
    controllers:
      - {kind: iddottc, label: paper, beta: 0.5, c: -0.3}
      - {kind: iddottc, label: plus, preset: plus}
      - {kind: feedforward}
      - {kind: mfac}
    tune: {enabled: true, trials: 24, kinds: [one_step, mpc, mfac, pid]}
"""

from __future__ import annotations

import os
import re
from collections.abc import Sequence
from pathlib import Path
from typing import Annotated, Any, Literal

import yaml
from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    StrictInt,
    ValidationError,
    field_validator,
    model_serializer,
    model_validator,
)

from ._config_errors import format_errors
from ._errors import ConfigError
from ._io import YAML_MAX_DEPTH, YAML_MAX_NODES, parse_yaml
from ._plant_file import load_plant
from .tuning import PEERS, SPACES

__all__ = [
    "YAML_MAX_DEPTH",
    "YAML_MAX_NODES",
    "ControllerSpec",
    "DataSpec",
    "ModelSpec",
    "PlantSpec",
    "ReferenceSpec",
    "RunConfig",
    "TuneSpec",
    "apply_overrides",
    "format_errors",
    "load_config",
    "load_plant",
    "load_sectioned",
    "parse_yaml",
]

#: the largest seed (numpy's and JAX's seeds are 32-bit unsigned integers)
MAX_SEED = 2**32 - 1
#: excitation keywords a run sets itself, never through ``data.options``
_DATA_OWN_KEYS = ("seed", "steps", "signal", "amplitude")


class Strict(BaseModel):
    """A frozen pydantic model that rejects unknown keys (every config section)."""

    model_config = ConfigDict(extra="forbid", frozen=True)


class PlantSpec(Strict):
    """A suite plant by ``name`` or a user plant from ``file`` + ``factory``."""

    name: str | None = None
    file: str | None = None
    factory: Annotated[str, Field(pattern=r"^[A-Za-z_][A-Za-z0-9_]*$")] = "make_plant"
    options: dict[str, Any] = Field(default_factory=dict)

    @model_validator(mode="after")
    def _one_source(self) -> PlantSpec:
        if (self.name is None) == (self.file is None):
            raise ValueError("give exactly one of 'name' (a suite plant) or 'file' (your own)")
        return self


class ReferenceSpec(Strict):
    """The reference: the plant's default, or one of :mod:`iddc.reference`'s shapes."""

    kind: Literal["default", "sine", "multisine", "square", "step", "constant"] = "default"
    options: dict[str, Any] = Field(default_factory=dict)


class DataSpec(Strict):
    """Excitation (Phase A): signal, length and amplitude."""

    signal: Literal["uniform", "aprbs", "multisine"] = "aprbs"
    steps: Annotated[StrictInt, Field(ge=50, le=10_000_000)] = 3000
    amplitude: Annotated[float, Field(gt=0, le=1)] = 1.0
    options: dict[str, Any] = Field(default_factory=dict)

    @field_validator("options")
    @classmethod
    def _not_own_keys(cls, options: dict[str, Any]) -> dict[str, Any]:
        taken = [k for k in _DATA_OWN_KEYS if k in options]
        if taken:
            raise ValueError(
                f"data.options cannot set {_quoted(taken)}: the run's seed is the top-level "
                f"'seed', and steps, signal and amplitude are keys of 'data' itself"
            )
        return options


class ModelSpec(Strict):
    """Per-agent network and its training (Phase B), the arguments of :func:`iddc.fit`.

    ``lags: [n_y, n_u]`` is the agents' order (NARX: the regressor also holds the
    last ``n_y - 1`` outputs and ``n_u - 1`` inputs); the default ``[1, 1]``, the
    paper's first-order agent, is left out of the dumped config, so a config that
    does not set it keeps its digest (existing run folders resume)."""

    hidden: list[Annotated[StrictInt, Field(ge=1, le=4096)]] = Field(
        default_factory=lambda: [64, 64]
    )
    activation: Literal["tanh", "softplus", "silu"] = "tanh"
    epochs: Annotated[StrictInt, Field(ge=1)] = 200
    batch_size: Annotated[StrictInt, Field(ge=1)] = 128
    learning_rate: Annotated[float, Field(gt=0, lt=1)] = 3e-3
    weight_decay: Annotated[float, Field(ge=0)] = 1e-5
    validation: Annotated[float, Field(gt=0, lt=1)] = 0.2
    patience: Annotated[StrictInt, Field(ge=1)] = 30
    lags: tuple[int, int] = (1, 1)

    @field_validator("lags", mode="before")
    @classmethod
    def _two_orders(cls, value: Any) -> Any:
        ok = (
            isinstance(value, list | tuple)
            and len(value) == 2
            and all(isinstance(v, int) and not isinstance(v, bool) and v >= 1 for v in value)
        )
        if not ok:
            raise ValueError(
                "lags must be [n_y, n_u], two integers >= 1 (the past outputs and inputs "
                "each agent's next output depends on; [1, 1]: first order)"
            )
        return tuple(value)

    @model_serializer(mode="wrap")
    def _default_lags_left_out(self, handler: Any) -> dict[str, Any]:
        data = handler(self)
        if tuple(self.lags) == (1, 1):
            data.pop("lags", None)
        return data


class ControllerSpec(Strict):
    """One controller: ``kind`` and its keyword arguments (checked when it is built)."""

    model_config = ConfigDict(extra="allow", frozen=True)
    #: one of the registry's kinds (:data:`iddc.control.KINDS`)
    kind: str
    #: also a file name (``trajectories/<label>.npz``): no path separators, no leading dot
    label: Annotated[str, Field(pattern=r"^[A-Za-z0-9_][A-Za-z0-9_.-]{0,63}$")] | None = None

    @field_validator("kind")
    @classmethod
    def _registered(cls, kind: str) -> str:
        from .control._registry import KINDS  # no JAX: the registry imports it lazily

        if kind not in KINDS:
            raise ValueError(f"unknown controller kind; valid kinds: {_quoted(KINDS)}")
        return kind

    @property
    def options(self) -> dict[str, Any]:
        return dict(self.__pydantic_extra__ or {})

    @property
    def name(self) -> str:
        return self.label or self.kind


def _quoted(names: Any) -> str:
    return ", ".join(repr(n) for n in names)


def _default_controllers() -> list[ControllerSpec]:
    return [
        ControllerSpec(kind="iddottc", label="paper"),
        ControllerSpec(kind="iddottc", label="plus", preset="plus"),
        ControllerSpec(kind="feedforward"),
        ControllerSpec(kind="one_step"),
        ControllerSpec(kind="mpc"),
        ControllerSpec(kind="mfac"),
        ControllerSpec(kind="pid"),
        ControllerSpec(kind="oracle"),
    ]


class MetricsSpec(Strict):
    skip: Annotated[StrictInt, Field(ge=0)] | None = None
    delta: Annotated[float, Field(gt=0)] | None = None


class TuneSpec(Strict):
    """Tune the peers before they run (:func:`iddc.tune`): every controller whose kind
    is in ``kinds`` gets the options it does not set from a seeded search of
    ``trials`` closed loops on the run's plant and reference (noise from the tuning
    seed, never the run's; with ``seeds`` > 1 each trial scores the mean over that many
    noise seeds). ``tune: false`` (or ``true``) is short for ``enabled``."""

    enabled: bool = True
    trials: Annotated[StrictInt, Field(ge=1, le=10_000)] = 24
    seeds: Annotated[StrictInt, Field(ge=1, le=100)] = 1
    #: kinds with a search space (:data:`iddc.tuning.SPACES`)
    kinds: list[str] = Field(default_factory=lambda: list(PEERS))

    @field_validator("kinds")
    @classmethod
    def _tunable(cls, kinds: list[str]) -> list[str]:
        unknown = [k for k in kinds if k not in SPACES]
        if unknown:
            raise ValueError(
                f"cannot tune controller kind(s) {unknown}; tunable kinds: {_quoted(SPACES)}"
            )
        return kinds

    @model_validator(mode="before")
    @classmethod
    def _from_bool(cls, value: Any) -> Any:
        return {"enabled": value} if isinstance(value, bool) else value


_DEFAULT_PLANT = "ring4_siso"


class RunConfig(Strict):
    """A whole run: excite → fit → control → metrics → figures → report."""

    name: Annotated[str, Field(pattern=r"^[A-Za-z0-9_.-]{1,64}$")] = "ring4"
    seed: Annotated[StrictInt, Field(ge=0, le=MAX_SEED)] = 0
    steps: Annotated[StrictInt, Field(ge=5, le=1_000_000)] = 200
    plant: PlantSpec = Field(default_factory=lambda: PlantSpec(name=_DEFAULT_PLANT))
    reference: ReferenceSpec = Field(default_factory=ReferenceSpec)
    data: DataSpec = Field(default_factory=DataSpec)
    model: ModelSpec = Field(default_factory=ModelSpec)
    controllers: list[ControllerSpec] = Field(default_factory=_default_controllers, min_length=1)
    metrics: MetricsSpec = Field(default_factory=MetricsSpec)
    tune: TuneSpec = Field(default_factory=TuneSpec)
    monitor: bool = True
    figures: list[Literal["png", "svg"]] = Field(default_factory=lambda: ["png", "svg"])

    @model_validator(mode="after")
    def _unique_labels(self) -> RunConfig:
        names = [c.name for c in self.controllers]
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            raise ValueError(f"controller names must be unique; repeated: {dup} (set 'label')")
        return self

    def to_yaml(self) -> str:
        """The resolved config (defaults filled in) as YAML."""
        return yaml.safe_dump(self.model_dump(mode="json"), sort_keys=False)


# ----------------------------------------------------------------------- loading
def parse_config(data: Any, *, source: str = "<config>", yaml_root: Any = None) -> RunConfig:
    """Validate a mapping (e.g. parsed YAML) into a :class:`RunConfig`."""
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ConfigError(
            f"{source}: the config must be a mapping of keys; got {type(data).__name__}"
        )
    try:
        return RunConfig.model_validate(_with_default_name(_with_recommended(data)))
    except ValidationError as exc:
        raise ConfigError(format_errors(exc, source, yaml_root)) from None


def _with_default_name(data: dict[str, Any]) -> dict[str, Any]:
    """``data`` with a run ``name`` where it has none: the plant's (a suite plant's
    name, a plant file's stem; ``ring4`` for the default plant), so that a run's folder
    says what ran."""
    plant = data.get("plant")
    if "name" in data or not isinstance(plant, dict):
        return data
    if isinstance(plant.get("name"), str) and plant["name"] != _DEFAULT_PLANT:
        name = plant["name"]
    elif isinstance(plant.get("file"), str) and plant.get("name") is None:
        name = Path(plant["file"]).stem
    else:
        return data
    name = re.sub(r"[^A-Za-z0-9_.-]+", "_", name)[:64].strip("_")
    return {**data, "name": name} if name else data


def _with_recommended(data: dict[str, Any]) -> dict[str, Any]:
    """``data`` with the suite plant's recommended run settings (``BenchmarkInfo.
    recommended``; none for the network suite) where it leaves them out."""
    plant = data.get("plant", {"name": _DEFAULT_PLANT})
    if not isinstance(name := plant.get("name") if isinstance(plant, dict) else None, str):
        return data
    from . import benchmarks

    try:
        recommended = benchmarks.info(name).recommended
    except Exception:  # an unknown plant: the validation names it
        return data
    out = dict(data)
    for key, value in recommended.items():
        section = out.get(key, {})
        if isinstance(value, dict) and isinstance(section, dict):
            out[key] = {**value, **section}
        elif key not in out:
            out[key] = value
    return out


def load_config(
    path: str | Path | None = None,
    *,
    overrides: list[str] = (),  # type: ignore[assignment]
) -> tuple[RunConfig, Path | None]:
    """Read and validate a YAML config (None: the built-in default run).

    ``overrides`` are ``key.path=value`` strings (the value parsed as YAML), applied
    before validation. Returns the config and the folder that relative paths in it
    (a user plant file) are resolved against.
    """
    if path is None:
        data: Any = {}
        root = None
        base = None
        source = "<default config>"
    else:
        p = Path(path)
        if not p.is_file():
            raise ConfigError(f"config file not found: {p}")
        try:
            text = p.read_text(encoding="utf-8")
        except (OSError, UnicodeDecodeError) as exc:
            raise ConfigError(f"{p}: cannot read the config as UTF-8 text ({exc})") from None
        try:
            root, data = parse_yaml(text, str(p))
        except yaml.YAMLError as exc:
            raise ConfigError(f"{p}: not valid YAML: {exc}") from None
        base = p.resolve().parent
        source = str(p)
    data = apply_overrides(data if data is not None else {}, overrides)
    return parse_config(data, source=source, yaml_root=root if not overrides else None), base


def apply_overrides(data: dict[str, Any], overrides: list[str]) -> dict[str, Any]:
    """Apply ``a.b[2].c=value`` overrides to a nested mapping (values parsed as YAML)."""
    import copy

    if not isinstance(data, dict):  # not a mapping: parse_config names what it is
        if overrides:
            raise ConfigError(
                f"--set needs a config that is a mapping of keys; got {type(data).__name__}"
            )
        return data
    data = copy.deepcopy(data)
    plant_created = "plant" not in data
    for item in overrides:
        if "=" not in item:
            raise ConfigError(f"--set expects key=value; got {item!r}")
        key, raw = item.split("=", 1)
        try:
            value = parse_yaml(raw, f"--set {item!r}")[1]
        except yaml.YAMLError as exc:
            raise ConfigError(f"--set {item!r}: the value is not valid YAML ({exc})") from None
        parts = [p for p in re.split(r"\.|\[(\d+)\]", key.strip()) if p]
        if not parts or not re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*", parts[0]):
            raise ConfigError(f"--set {item!r}: bad key path {key!r}")
        node: Any = data
        for i, part in enumerate(parts):
            last = i == len(parts) - 1
            idx: Any = int(part) if part.isdigit() else part
            if isinstance(idx, int):
                if idx == 0 and not isinstance(node, list):
                    raise ConfigError(f"--set {item!r}: {'.'.join(parts[:i])} is not a list")
                if not isinstance(node, list) or idx >= len(node):
                    raise ConfigError(f"--set {item!r}: no element [{idx}] at {key!r}")
            elif not isinstance(node, dict):
                raise ConfigError(f"--set {item!r}: {'.'.join(parts[:i])} is not a mapping")
            if last:
                node[idx] = value
            else:
                if isinstance(node, dict) and idx not in node:
                    node[idx] = _default_container(parts, i)
                node = node[idx]
    plant = data.get("plant") if isinstance(data, dict) else None
    if plant_created and isinstance(plant, dict) and "file" in plant:
        # --set plant.file=... without a plant: section: the user's plant, not the default
        if not any(item.split("=", 1)[0].strip() == "plant.name" for item in overrides):
            plant.pop("name", None)
    return data


def _default_container(parts: list[str], i: int) -> Any:
    """Container to create for a missing key; lists come from the defaults."""
    if parts[0] == "controllers" and i == 0:
        return [c.model_dump(exclude_none=True) for c in _default_controllers()]
    if parts[0] == "plant" and i == 0:  # the default plant, whose options are being set
        return {"name": _DEFAULT_PLANT}
    return {}


def load_sectioned(
    path: str | os.PathLike[str], section: str, overrides: Sequence[str] = ()
) -> tuple[dict[str, Any], dict[str, Any], Any, Path, str]:
    """Read a run config with an extra top-level ``section`` (``sweep``, ``deploy``).

    Returns ``(run_data, section_data, yaml_root, base_folder, text)``; overrides
    (``key.path=value``) apply to the whole document first, so ``--set
    sweep.seeds=[0,1]`` works.
    """
    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"config file not found: {p}")
    try:
        text = p.read_text(encoding="utf-8")
        root, data = parse_yaml(text, str(p))
    except (OSError, UnicodeDecodeError, yaml.YAMLError) as exc:
        raise ConfigError(f"{p}: not a readable YAML config ({exc})") from None
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ConfigError(f"{p}: the config must be a mapping of keys; got {type(data).__name__}")
    data = apply_overrides(data, list(overrides))
    sec = data.pop(section, None)
    if sec is None:
        sec = {}
    return data, sec, (root if not overrides else None), p.resolve().parent, text
