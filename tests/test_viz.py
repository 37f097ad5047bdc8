"""The predict picture's BEV panels: size, ego marker, metric scale bar, legend (hand-computed pixel positions)."""

import numpy as np

from stp3 import viz

XB = YB = [-32.0, 32.0, 1.0]  # the tiny grid: 64 x 64 cells of 1 m


def test_bev_panel_size_ego_marker_and_scale_bar():
    img = viz.render_bev(XB, YB, ego_size=(4.0, 2.0, 1.0))
    # 64 cells upscaled to about 512 px: 8 px per cell
    assert img.shape == (512, 512, 3)
    # the ego footprint spans x in [-1, 3] m, y in [-1, 1] m: display rows (32 - x) * 8, columns (32 - y) * 8;
    # its centre (x = 1, y = 0.5) is painted in the ego colour (the arrow runs along y = 0)
    assert tuple(img[(32 - 1) * 8, int((32 - 0.5) * 8)]) == viz.COLORS["ego"]
    # nothing of the car 2 m behind the rear of the footprint
    assert tuple(img[(32 + 3) * 8, 32 * 8]) == viz.COLORS["background"]
    # heading arrow: black pixels ahead of the footprint (x = 3 .. 7 m) on the centre line
    col = img[(32 - 7) * 8 : (32 - 3) * 8, 32 * 8]
    assert (col.max(1) < 60).any()
    # scale bar: 1/5 of 512 px at 0.125 m/px is 12.8 m -> a 10 m bar = 80 px from x = 10, 12 px above the bottom
    row = img[512 - 12]
    assert (row[10:91].max(1) < 60).all()
    assert (row[95:200].min(1) > 200).all()


def test_cost_panel_has_the_ego_and_scale_bar_when_given_the_grid():
    cost = np.zeros((64, 64), np.float32)
    img = viz.overlay_cost(cost, x_bound=XB, y_bound=YB, ego_size=(4.0, 2.0, 1.0))
    assert img.shape == (512, 512, 3)
    assert tuple(img[(32 - 1) * 8, int((32 - 0.5) * 8)]) == viz.COLORS["ego"]
    assert (img[512 - 12, 10:91].max(1) < 60).all()


def test_legend_wraps_to_the_width():
    names = list(viz.LABELS)
    wide = viz.legend(4000, names)
    narrow = viz.legend(600, names)
    assert wide.shape[1] == 4000 and narrow.shape[1] == 600
    assert narrow.shape[0] > wide.shape[0]  # more rows
    # every entry draws its colour swatch / line somewhere
    for n in names:
        c = np.array(viz.COLORS[n])
        assert (np.abs(wide.astype(int) - c).sum(-1) == 0).any(), n
