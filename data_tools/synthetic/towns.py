"""Named towns: fixed road layouts, split into towns to train on and towns held out for evaluation.

A world (``stp3 synth --seed SEED``) is one town: without a name, the town's layout is drawn from the seed itself
(every seed is a different city); with ``--town NAME`` the layout (roads, lanes, closed segments, buildings, ground
tint, sun) is the named town's whatever the seed, and the seed draws only the drives, traffic and road grades. A
benchmark trains on ``TRAIN_TOWNS`` and evaluates on ``HELDOUT_TOWNS``, which no training world contains.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from stp3.errors import UserError

from .world import City, make_city


@dataclass(frozen=True)
class Town:
    name: str
    layout_seed: int  # the seed make_city draws the town from
    split: str  # "train" or "heldout"
    # whether the town keeps the one-way roads its seed draws (the others stay two-way, as the measurements in the
    # docs were made on them; the rest of a layout does not depend on its one-way draw)
    one_way: bool = False


TOWNS = {
    t.name: t
    for t in (
        # 1 lane each way, parking strips, one closed segment
        Town("ashford", 101, "train"),
        # 2 lanes, parking, two closed segments
        Town("brookfield", 102, "train"),
        # 3 lanes, parking, two closed segments, an inner east-west road one-way eastbound (six lanes)
        Town("carrow", 107, "train", one_way=True),
        # 2 lanes without parking strips, one closed segment
        Town("dunmore", 110, "train"),
        # 2 lanes without parking, three closed segments
        Town("eastleigh", 119, "heldout"),
        # 3 lanes, parking, two closed segments
        Town("fairhaven", 123, "heldout"),
        # 1 lane, parking, no closed segment, two crossing one-way inner roads (one eastbound, one southbound)
        Town("glenmoor", 158, "heldout", one_way=True),
    )
}
TRAIN_TOWNS = tuple(n for n, t in TOWNS.items() if t.split == "train")
HELDOUT_TOWNS = tuple(n for n, t in TOWNS.items() if t.split == "heldout")


def check_town(town: str | None) -> str | None:
    """The town name (lower case), None for none; UserError for an unknown one."""
    if town is None or town == "":
        return None
    name = str(town).strip().lower()
    if name not in TOWNS:
        raise UserError(f"unknown town {town!r}: use one of {', '.join(TOWNS)}")
    return name


def town_city(seed: int, town: str | None = None) -> City:
    """The city of the world ``stp3 synth --seed seed [--town town]`` writes."""
    name = check_town(town)
    layout_seed = TOWNS[name].layout_seed if name else seed
    city = make_city(np.random.default_rng([layout_seed, 1]), one_way=TOWNS[name].one_way if name else True)
    city.town = name or seed_town(seed)
    return city


def seed_town(seed: int) -> str:
    """The name a world seed's own layout goes by in scene descriptions and results ("seed-3")."""
    return f"seed-{int(seed)}"


def check_held_out(train_towns, eval_towns) -> None:
    """UserError when an evaluation town is one that training saw (town names as City.town: a named town or a
    seed's own layout, "seed-S")."""
    seen = sorted(set(t for t in train_towns if t) & set(t for t in eval_towns if t))
    if seen:
        raise UserError(
            f"evaluation on town(s) {', '.join(seen)} that training saw: evaluate on held-out towns "
            f"({', '.join(HELDOUT_TOWNS)}) or towns not trained on"
        )
