"""The names of the training stages, in schedule order.

A leaf module: the config schema keys its per-stage settings (``optim.lr_factor``, ``optim.skip_losses``,
``optim.freeze``) by these names and the stage registry (:mod:`stp3.stages`) defines one entry per name, so that
neither of the two has to import the other.
"""

STAGE_NAMES: tuple[str, ...] = ("perception", "prediction", "planning", "ego-mlp")
