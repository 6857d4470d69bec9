"""The seeds every tuning run used (the paper's three) and the held-out sets that no tuning run used.

Results are reported on held-out seeds; a figure on the tuning seeds says so. Each held-out set after the
first was added when the sets before it had informed a hypothesis, so that hypothesis is confirmed on seeds
no run had used (docs/DECISIONS.md, "Tuning and held-out seeds", says which hypothesis opened which set).
"""

from types import MappingProxyType

TUNING_SEEDS = (1, 27182, 31415)
HELD_OUT_SEEDS = (100, 200, 300)
FRESH_SEEDS = (400, 500, 600)
THIRD_SEEDS = (700, 800, 900)
FOURTH_SEEDS = (1000, 1100, 1200)
FIFTH_SEEDS = (1300, 1400, 1500)
SIXTH_SEEDS = (1600, 1700, 1800)
SEVENTH_SEEDS = (1900, 2000, 2100)
EIGHTH_SEEDS = (2200, 2300, 2400)
NINTH_SEEDS = (2500, 2600, 2700)
TENTH_SEEDS = (2800, 2900, 3000)

# Every set by the name seed_group gives a run whose seeds all come from it, in the order they were added.
SEED_SETS = MappingProxyType({
    "tuning": TUNING_SEEDS,
    "held-out": HELD_OUT_SEEDS,
    "fresh held-out": FRESH_SEEDS,
    "third held-out": THIRD_SEEDS,
    "fourth held-out": FOURTH_SEEDS,
    "fifth held-out": FIFTH_SEEDS,
    "sixth held-out": SIXTH_SEEDS,
    "seventh held-out": SEVENTH_SEEDS,
    "eighth held-out": EIGHTH_SEEDS,
    "ninth held-out": NINTH_SEEDS,
    "tenth held-out": TENTH_SEEDS,
})


def seed_group(seeds) -> str:
    """The name in SEED_SETS of the one set that holds all of ``seeds``; ``held-out`` for seeds from
    several held-out sets (or none, so long as no tuning seed is among them); ``mixed`` otherwise."""
    seeds = set(int(s) for s in seeds)
    for name, members in SEED_SETS.items():
        if seeds <= set(members):
            return name
    return "held-out" if not seeds & set(TUNING_SEEDS) else "mixed"
