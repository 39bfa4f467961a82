"""The cell's liquids and their densities: the balance weighs grams, the workflows speak millilitres.

Densities are typical values at room to incubator temperature (culture media with serum about
1.007 g/mL, phosphate-buffered saline 1.005, trypsin-EDTA in saline 1.004); a 0.3 % error here is
0.15 mL at 50 mL, far below what a pour varies by. The twin computes the mass it weighs with the same
table, so its balance readings hold no density error; a real cell's liquids may differ by that much.
"""

from __future__ import annotations

WATER_G_PER_ML = 0.998
DENSITY_G_PER_ML: dict[str, float] = {"media": 1.007, "washing solution": 1.005, "trypsin": 1.004}
# Other names the cell's records use for the same liquids.
ALIASES = {"spent media": "media", "wash": "washing solution"}


def density_g_per_ml(liquid: str) -> float:
    """Density of a liquid by name; a mixture (``"media + trypsin"``) by the mean of its parts, unknown
    names as water."""
    parts = [p.strip() for p in liquid.split(" + ") if p.strip()]
    values = [DENSITY_G_PER_ML.get(ALIASES.get(p, p), WATER_G_PER_ML) for p in parts]
    return sum(values) / len(values) if values else WATER_G_PER_ML
