"""The Theorem 2 monitor's result, a plain record of NumPy series (no JAX needed to
read, draw or store one): :func:`iddc.monitor.theorem2_monitor` computes it."""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

__all__ = ["Theorem2Report"]

_SERIES = ("delta_c", "delta_p", "g_true_norm", "g_hat_norm", "g_check_norm")


@dataclasses.dataclass(frozen=True)
class Theorem2Report:
    """Per-step monitor series (index k, NaN where undefined) and the summary.

    ``fraction`` is the share of steps k ≥ 2 (with both δ's defined) on which
    ``max(δ_c, δ_p) < threshold``; ``no_root_fraction`` the share of rows (i, j, k)
    where the mean-value equation had no root in (0, 1) and the least-squares α was
    used instead; ``reference_residual`` the largest ‖y*(k+1) − f(x*(k))‖ of the
    true reference input (large values mean the reference is not reachable in D_u).
    """

    delta_c: np.ndarray
    delta_p: np.ndarray
    g_true_norm: np.ndarray
    g_hat_norm: np.ndarray
    g_check_norm: np.ndarray
    threshold: float
    fraction: float
    no_root_fraction: float
    reference_residual: float
    norm: str

    def to_dict(self) -> dict[str, Any]:
        def clean(a: np.ndarray) -> list[float | None]:
            return [None if not np.isfinite(v) else float(v) for v in a]

        return {
            "threshold": self.threshold,
            "fraction": self.fraction,
            "no_root_fraction": self.no_root_fraction,
            "reference_residual": self.reference_residual,
            "norm": self.norm,
            **{k: clean(getattr(self, k)) for k in _SERIES},
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Theorem2Report:
        """Inverse of :meth:`to_dict` (``None`` entries of a series back to NaN)."""
        series = {k: np.array([np.nan if v is None else v for v in d[k]], float) for k in _SERIES}
        return cls(
            **series, threshold=float(d["threshold"]), fraction=float(d["fraction"]),
            no_root_fraction=float(d["no_root_fraction"]),
            reference_residual=float(d["reference_residual"]), norm=str(d["norm"]),
        )  # fmt: skip
