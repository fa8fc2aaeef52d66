"""Pose estimates and their JSON form.

[P] pure. A :class:`Pose` is in the map frame: ``x``, ``y`` metres, ``theta`` radians
(REP-103: counter-clockwise from the x axis, in (-pi, pi]), ``cov`` the 3 x 3 covariance
of (x, y, theta) over the whole particle set (variances, i.e. 1-sigma squared; m^2, m rad,
rad^2), plus the filter's health at that moment. On a map with floors ``floor`` is the
floor the estimate is on (the map's floor number); None on a map without floors.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray


def _frozen_cov(cov: Any) -> NDArray[np.float64]:
    a = np.array(cov, dtype=np.float64)
    if a.shape != (3, 3):
        a = a.reshape(3, 3)
    a.setflags(write=False)  # (the .flags object would be built, and churned, per pose)
    return a


@dataclass(frozen=True, slots=True)
class Pose:
    """A pose estimate. ``cov`` is 3 x 3 (x, y, theta), 1-sigma squared; ``floor`` the
    estimate's floor on a map with floors (None without)."""

    x: float
    y: float
    theta: float
    cov: NDArray[np.float64] = field(default_factory=lambda: _frozen_cov(np.zeros((3, 3))))
    converged: bool = False
    ess: float = 0.0
    n_particles: int = 0
    cluster_weight: float = 1.0
    floor: int | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "cov", _frozen_cov(self.cov))

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Pose):
            return NotImplemented
        return (
            (self.x, self.y, self.theta, self.converged, self.ess, self.n_particles)
            == (other.x, other.y, other.theta, other.converged, other.ess, other.n_particles)
            and self.cluster_weight == other.cluster_weight
            and self.floor == other.floor
            and bool(np.array_equal(self.cov, other.cov))
        )

    __hash__ = None  # type: ignore[assignment]

    def error_m(self, x_m: float, y_m: float) -> float:
        """Euclidean distance from ``(x_m, y_m)``, metres."""
        return math.hypot(self.x - x_m, self.y - y_m)

    def to_dict(self) -> dict[str, Any]:
        """A JSON-ready dict: ``x, y, theta, cov`` (row-major list of 9) and health, and
        ``floor`` when it is known (a map with floors)."""
        d: dict[str, Any] = {
            "x": self.x,
            "y": self.y,
            "theta": self.theta,
            "cov": [float(v) for v in self.cov.reshape(-1)],
            "converged": self.converged,
            "ess": self.ess,
            "n_particles": self.n_particles,
            "cluster_weight": self.cluster_weight,
        }
        if self.floor is not None:
            d["floor"] = self.floor
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Pose:
        """Inverse of :meth:`to_dict` (extra keys ignored)."""
        return cls(
            x=float(d["x"]),
            y=float(d["y"]),
            theta=float(d["theta"]),
            cov=np.array(d.get("cov", [0.0] * 9), dtype=np.float64).reshape(3, 3),
            converged=bool(d.get("converged", False)),
            ess=float(d.get("ess", 0.0)),
            n_particles=int(d.get("n_particles", 0)),
            cluster_weight=float(d.get("cluster_weight", 1.0)),
            floor=None if d.get("floor") is None else int(d["floor"]),
        )
