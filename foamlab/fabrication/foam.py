"""How much foam to mix for a mould: volume, cured mass, and each component's mass.

A two-part polyurethane foam is weighed out as parts A and B in the product's mix ratio,
stirred, poured, and expands as it cures until it fills the closed mould. The cured
foam's mass is the cavity's volume times the cured density (Table I's 160 kg/m^3 for the
paper's hands); the liquid poured is that mass plus what stays in the cup; its volume
before it rises is the mass over the mixed liquid's density, so the expansion ratio
says how much of the cavity the liquid fills at first.

The paper casts its hands in Smooth-On FlexFoam-iT! (its footnote 1: "Smooth-On
FlexFoam-iT! Series"). Smooth-On names each grade by its cured density in lb/ft^3, and
Table I's density, 160 kg/m^3 = 10.0 lb/ft^3, is FlexFoam-iT! X's, so that is the
example product (:data:`FLEXFOAM_IT_X`); its other figures are from Smooth-On's
FlexFoam-iT! Series technical bulletin (smooth-on.com, "FlexFoam-iT! Series" TB) as we
recorded them; they could not be re-checked from the machine this was written on, so
**check the bulletin that comes with your kit before mixing** and build a
:class:`FoamProduct` with its numbers.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass

__all__ = ["FoamProduct", "FoamMix", "foam_to_mix", "FLEXFOAM_IT_X", "LB_PER_FT3"]

#: 1 lb/ft^3 in kg/m^3
LB_PER_FT3 = 0.45359237 / 0.3048 ** 3


@dataclass(frozen=True)
class FoamProduct:
    """A two-part castable foam.

    Parameters
    ----------
    name : product name.
    density : cured density in a closed mould, kg/m^3.
    mix_ratio : (A, B) parts by weight.
    liquid_density : density of the mixed, not yet risen liquid, kg/m^3.
    pot_life, demould_time : seconds (informative).
    source : where the figures come from.

    Example
    -------
    >>> FoamProduct("test foam", 100.0, (1, 1), 1000.0).expansion
    10.0
    """

    name: str
    density: float
    mix_ratio: tuple
    liquid_density: float
    pot_life: float | None = None
    demould_time: float | None = None
    source: str = ""

    def __post_init__(self):
        for what in ("density", "liquid_density"):
            value = getattr(self, what)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ValueError(f"FoamProduct.{what} must be a positive density in kg/m^3, got {value!r}")
        if self.liquid_density <= self.density:
            raise ValueError(f"FoamProduct.liquid_density ({self.liquid_density} kg/m^3) must exceed the cured "
                             f"density ({self.density} kg/m^3): a foam expands as it cures")
        ratio = self.mix_ratio
        if (not isinstance(ratio, (tuple, list)) or len(ratio) != 2
                or not all(isinstance(r, (int, float)) and math.isfinite(r) and r > 0 for r in ratio)):
            raise ValueError(f"FoamProduct.mix_ratio must be two positive parts by weight (A, B), got {ratio!r}")

    @property
    def expansion(self) -> float:
        """Volume of cured foam per volume of liquid poured (free rise)."""
        return self.liquid_density / self.density


#: Smooth-On FlexFoam-iT! X, the 10 lb/ft^3 grade of the FlexFoam-iT! Series (the paper's
#: footnote 1 names the series; Table I's 160 kg/m^3 is this grade's density). Mix ratio,
#: liquid density, pot life and demould time as recorded from Smooth-On's FlexFoam-iT!
#: Series technical bulletin; check them against the bulletin of your kit.
FLEXFOAM_IT_X = FoamProduct(
    name="Smooth-On FlexFoam-iT! X",
    density=10.0 * LB_PER_FT3,
    mix_ratio=(1.0, 2.0),
    liquid_density=1050.0,
    pot_life=35.0,
    demould_time=2 * 3600.0,
    source="Smooth-On, FlexFoam-iT! Series technical bulletin (smooth-on.com); density from the grade's "
           "name (10 lb/ft^3); mix ratio 1A:2B by weight, mixed-liquid density ~1.05 g/cm^3, pot life ~35 s, "
           "demould ~2 h as recorded, NOT re-checked here: check the bulletin of your kit",
)


@dataclass(frozen=True)
class FoamMix:
    """What to weigh out (SI: m^3, kg)."""

    product: str
    volume: float            # cavity to fill, m^3
    cured_mass: float        # foam in the hand, kg
    mix_mass: float          # A + B to weigh out (cured mass + what stays in the cup), kg
    mass_a: float
    mass_b: float
    liquid_volume: float     # of the mixed liquid before it rises, m^3
    fill_fraction: float     # liquid volume / cavity volume: how full the mould is at first
    waste: float

    def to_dict(self) -> dict:
        """Plain numbers, plus grams and cm^3 for reading."""
        d = asdict(self)
        d.update(volume_cm3=round(self.volume * 1e6, 2), cured_mass_g=round(self.cured_mass * 1e3, 2),
                 mix_mass_g=round(self.mix_mass * 1e3, 2), mass_a_g=round(self.mass_a * 1e3, 2),
                 mass_b_g=round(self.mass_b * 1e3, 2), liquid_volume_cm3=round(self.liquid_volume * 1e6, 2))
        return d

    def __str__(self):
        return (f"{self.product}: {self.volume * 1e6:.1f} cm^3 of foam = {self.cured_mass * 1e3:.1f} g cured; "
                f"weigh out {self.mass_a * 1e3:.1f} g of A and {self.mass_b * 1e3:.1f} g of B "
                f"({self.mix_mass * 1e3:.1f} g, {100 * self.waste:.0f} % for the cup); the liquid "
                f"({self.liquid_volume * 1e6:.1f} cm^3) fills {100 * self.fill_fraction:.0f} % of the mould "
                f"before it rises")


def foam_to_mix(volume: float, product: FoamProduct = FLEXFOAM_IT_X, *, density: float | None = None,
                waste: float = 0.10) -> FoamMix:
    """The foam to mix for a cavity of ``volume`` m^3.

    Parameters
    ----------
    volume : cavity volume in m^3 (e.g. ``mould(hand).cavity_volume`` or ``hand.volume``).
    product : the foam (its density, mix ratio and liquid density).
    density : cured density to aim for, kg/m^3 (default the product's; e.g. the
        simulator's ``Material.density``). Packing more foam into the mould than its
        free rise makes it denser and stiffer.
    waste : share of the mix that stays in the cup and on the stirrer (0.10: 10 %).

    Example
    -------
    >>> mix = foam_to_mix(100e-6)                  # 100 cm^3 of FlexFoam-iT! X
    >>> round(mix.cured_mass * 1e3, 1), round(mix.mass_a * 1e3, 2), round(mix.mass_b * 1e3, 2)
    (16.0, 5.93, 11.87)
    """
    if not (isinstance(volume, (int, float)) and math.isfinite(volume) and volume > 0):
        raise ValueError(f"volume must be a positive volume in m^3 (e.g. 1.67e-4 for 167 cm^3), got {volume!r}")
    if volume > 1e-1:
        raise ValueError(f"volume {volume} m^3 is larger than any hand; give m^3 (1 cm^3 = 1e-6 m^3)")
    if not isinstance(product, FoamProduct):
        raise TypeError(f"product must be a FoamProduct, got {type(product).__name__}")
    rho = product.density if density is None else float(density)
    if not (math.isfinite(rho) and 0 < rho < product.liquid_density):
        raise ValueError(f"density must be a cured density in kg/m^3 below the liquid's "
                         f"({product.liquid_density} kg/m^3), got {density!r}")
    if not (isinstance(waste, (int, float)) and 0 <= waste < 1):
        raise ValueError(f"waste must be a share in [0, 1), e.g. 0.1 for 10 %, got {waste!r}")
    cured = volume * rho
    mix = cured / (1.0 - waste)
    a, b = product.mix_ratio
    liquid = cured / product.liquid_density
    return FoamMix(product.name, float(volume), float(cured), float(mix), float(mix * a / (a + b)),
                   float(mix * b / (a + b)), float(liquid), float(liquid / volume), float(waste))
