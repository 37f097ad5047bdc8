"""Depth-bin targets at the feature resolution, as the cache stores them (``depth/bins``, uint8) and the dataset
reads them: what they depend on, whether a config fits uint8 bins, and one sample's bins from its LiDAR points.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from stp3.config import Config
from stp3.data.images import image_transform
from stp3.data.targets import depth_bin_targets
from stp3.errors import UserError


def depth_bins_spec(cfg: Config) -> dict[str, Any]:
    """What the precomputed depth bins depend on (stored as the cache attribute ``depth_bins``)."""
    return {
        "feature_size": list(cfg.feature_size),
        "d_bound": [float(x) for x in cfg.lift.d_bound],
        "ignore_index": int(cfg.depth.ignore_index),
    }


def check_depth_bins_config(cfg: Config) -> None:
    """UserError unless D bins and the ignore index fit the cache's uint8 depth bins without colliding."""
    ignore, D = int(cfg.depth.ignore_index), cfg.depth_bins
    if not (D <= ignore <= 255):
        raise UserError(
            f"config keys 'depth.ignore_index'={ignore} and 'lift.d_bound' ({D} bins): the cache stores "
            "depth bins as uint8, so the ignore index must be in [D, 255] (and D <= 255)"
        )


def sample_depth_bins(uvd: list[np.ndarray], sizes_hw: np.ndarray, cfg: Config) -> np.ndarray:
    """Depth-bin targets of one sample's cameras for the cache (targets.depth_bin_targets under the config's
    resize and crop).

    uvd: N arrays (P_c, 3) (u, v original pixels, d metres); sizes_hw: (N, 2) original (H, W).
    Returns (N, H_e, W_e) uint8. UserError when the bins or the ignore index do not fit in uint8."""
    check_depth_bins_config(cfg)
    ignore = int(cfg.depth.ignore_index)
    params = [image_transform(tuple(int(x) for x in hw), cfg.image) for hw in np.asarray(sizes_hw)]
    scale = np.array([p[0] for p in params], np.float64)
    crop = np.array([p[1:] for p in params], np.float64).reshape(-1, 2)
    d = depth_bin_targets(
        uvd, scale, crop, tuple(cfg.image.final_dim), cfg.feature_size, cfg.lift.d_bound, ignore
    )
    return d.astype(np.uint8)
