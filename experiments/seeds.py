"""The seeds every tuning run used (the paper's three) and the held-out seeds that no tuning run used.

Results are reported on the held-out seeds; a figure on the tuning seeds says so (docs/DECISIONS.md,
"Tuning and held-out seeds").
"""

TUNING_SEEDS = (1, 27182, 31415)
HELD_OUT_SEEDS = (100, 200, 300)
# A second held-out set, for a hypothesis that the first set's rows informed (docs/DECISIONS.md, "Tuning
# and held-out seeds"); seed_group calls it held-out too.
FRESH_SEEDS = (400, 500, 600)
# A third held-out set: by H14 both sets above had informed the compact configurations (docs/DECISIONS.md,
# "Tuning and held-out seeds"), so a hypothesis drawn from them is confirmed on seeds that no run has used.
THIRD_SEEDS = (700, 800, 900)
# A fourth held-out set: H15's held-out row on the third set informed H16 (docs/DECISIONS.md, "Tuning and
# held-out seeds").
FOURTH_SEEDS = (1000, 1100, 1200)
# A fifth held-out set: H16's held-out row on the fourth set informed H17 (docs/DECISIONS.md, "Tuning and
# held-out seeds").
FIFTH_SEEDS = (1300, 1400, 1500)
# A sixth held-out set: H18 was drawn from every committed study's restarts, held-out rows included
# (docs/DECISIONS.md, "Tuning and held-out seeds").
SIXTH_SEEDS = (1600, 1700, 1800)
# A seventh held-out set: H19 was screened on the sixth set (docs/DECISIONS.md, "Tuning and held-out seeds").
SEVENTH_SEEDS = (1900, 2000, 2100)


def seed_group(seeds) -> str:
    """``tuning`` (all tuning seeds), ``held-out`` (none of them), ``fresh held-out`` (the second held-out
    set's alone), ``third held-out``, ``fourth held-out``, ``fifth held-out``, ``sixth held-out`` or
    ``seventh held-out`` (that set's alone) or ``mixed``."""
    seeds = set(int(s) for s in seeds)
    if seeds <= set(TUNING_SEEDS):
        return "tuning"
    if seeds <= set(FRESH_SEEDS):
        return "fresh held-out"
    if seeds <= set(THIRD_SEEDS):
        return "third held-out"
    if seeds <= set(FOURTH_SEEDS):
        return "fourth held-out"
    if seeds <= set(FIFTH_SEEDS):
        return "fifth held-out"
    if seeds <= set(SIXTH_SEEDS):
        return "sixth held-out"
    if seeds <= set(SEVENTH_SEEDS):
        return "seventh held-out"
    return "held-out" if not seeds & set(TUNING_SEEDS) else "mixed"
