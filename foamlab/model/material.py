"""Foam material parameters (paper Table I) and their Lame constants."""
from __future__ import annotations

from dataclasses import dataclass
import math

__all__ = ["Material"]


@dataclass(frozen=True)
class Material:
    """An isotropic compressible Neo-Hookean foam.

    Parameters
    ----------
    density : float
        Mass density rho in kg/m^3.
    youngs_modulus : float
        Young's modulus E in Pa.
    poisson_ratio : float
        Poisson's ratio nu, in (-1, 0.5).

    Example
    -------
    >>> m = Material.table_i()
    >>> m.density, m.youngs_modulus, m.poisson_ratio
    (160.0, 3000000.0, 0.25)
    >>> round(m.mu), round(m.lam)
    (1200000, 1200000)
    """

    density: float = 160.0
    youngs_modulus: float = 3.0e6
    poisson_ratio: float = 0.25

    def __post_init__(self):
        for name in ("density", "youngs_modulus", "poisson_ratio"):
            value = getattr(self, name)
            if not isinstance(value, (int, float)) or not math.isfinite(value):
                raise ValueError(f"Material.{name} must be a finite number, got {value!r}")
        if self.density < 0:
            raise ValueError(f"Material.density must be >= 0 kg/m^3, got {self.density}")
        if self.youngs_modulus <= 0:
            raise ValueError(f"Material.youngs_modulus must be > 0 Pa, got {self.youngs_modulus}")
        if not -1.0 < self.poisson_ratio < 0.5:
            raise ValueError(
                f"Material.poisson_ratio must lie in (-1, 0.5) for a compressible solid, "
                f"got {self.poisson_ratio}")

    @classmethod
    def table_i(cls) -> "Material":
        """The paper's Table I: 160 kg/m^3, 3e6 Pa, 0.25."""
        return cls(160.0, 3.0e6, 0.25)

    @property
    def mu(self) -> float:
        """Shear modulus mu = E / (2 (1 + nu)) in Pa."""
        return self.youngs_modulus / (2.0 * (1.0 + self.poisson_ratio))

    @property
    def lam(self) -> float:
        """First Lame parameter lambda = E nu / ((1 + nu)(1 - 2 nu)) in Pa."""
        nu = self.poisson_ratio
        return self.youngs_modulus * nu / ((1.0 + nu) * (1.0 - 2.0 * nu))

    def to_dict(self) -> dict:
        return {"density": self.density, "youngs_modulus": self.youngs_modulus,
                "poisson_ratio": self.poisson_ratio}
