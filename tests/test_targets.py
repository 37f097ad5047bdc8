"""Targets against hand-computed cases: box rasterization, visibility filter, centerness / offset / flow, depth bins."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from stp3.data.targets import (
    box_corners_2d,
    depth_bin_targets,
    instance_targets,
    rasterize_boxes,
    visibility_keep,
)
from stp3.geometry import BEVGrid

GRID = BEVGrid(
    (-4.0, 4.0, 1.0), (-4.0, 4.0, 1.0), (-10.0, 10.0, 20.0)
)  # 8 x 8 cells, centres at +-0.5 .. 3.5


def test_axis_aligned_box_covers_exactly_the_cells_whose_centres_are_inside():
    # box centred at (1.0, -0.5): length 3 along x (x in [-0.5, 2.5]), width 2 along y (y in [-1.5, 0.5])
    out = rasterize_boxes(
        GRID, np.array([[1.0, -0.5, 0]]), np.array([[2.0, 3.0, 1.5]]), np.array([0.0]), np.array([7])
    )
    # x centres inside: -0.5?, 0.5, 1.5, 2.5 (closed edges) -> i = 3, 4, 5, 6; y centres -1.5, -0.5, 0.5 -> j = 2, 3, 4
    expect = np.zeros((8, 8), dtype=np.int64)
    expect[3:7, 2:5] = 7
    np.testing.assert_array_equal(out, expect)


def test_rotated_box_footprint_follows_yaw():
    # a 1 x 5 m box along the diagonal x = y through the origin (yaw 45 deg)
    out = rasterize_boxes(
        GRID, np.array([[0.0, 0.0]]), np.array([[1.0, 5.0]]), np.array([np.pi / 4]), np.array([1])
    )
    on = np.argwhere(out == 1)
    # cells (i, j) with centres (i - 3.5, j - 3.5): on the diagonal i == j, |centre| <= 2.5 along it
    assert {tuple(x) for x in on} == {(2, 2), (3, 3), (4, 4), (5, 5)}


def test_box_partly_outside_the_grid_is_clipped_not_wrapped():
    out = rasterize_boxes(
        GRID, np.array([[4.0, 0.5]]), np.array([[0.8, 3.0]]), np.array([0.0]), np.array([1])
    )
    assert out.sum() == 2 and out[6:, 4].tolist() == [1, 1]  # x centres 2.5, 3.5 and y centre 0.5
    assert out[:2].sum() == 0


def test_box_corners():
    c = box_corners_2d(np.array([[1.0, 2.0]]), np.array([[2.0, 4.0]]), np.array([np.pi / 2]))
    # length 4 now along +y, width 2 along x
    np.testing.assert_allclose(c[0], [[0, 4], [0, 0], [2, 0], [2, 4]], atol=1e-12)


def test_visibility_filter_matches_fiery_rule():
    R = 2
    # instance 1: level 1 at t=0, level 3 at t=1, level 1 at t=2 (future)
    # instance 2: level 1 always -> never kept
    # instance 3: appears only in the future with level 4 -> dropped (not seen in past / present)
    # instance 4: level 2 at t=0, level 1 at t=1 -> kept at t=0, dropped at t=1 (the reference skips every
    #             level-1 box outside the prediction frames), kept in the future (it was kept at t=0)
    vis = np.array([1, 3, 1, 1, 1, 1, 4, 2, 1, 1])
    frame = np.array([0, 1, 2, 0, 1, 2, 2, 0, 1, 2])
    inst = np.array([1, 1, 1, 2, 2, 2, 3, 4, 4, 4])
    keep = visibility_keep(vis, frame, inst, R, min_visibility=2)
    assert keep.tolist() == [False, True, True, False, False, False, False, True, False, True]


def _reference_rule_by_hand(vis_seq, R):
    """The reference's loop written out (ST-P3 NuscenesData.__getitem__ / get_birds_eye_view_label, one
    instance): frames < R skip visibility 1 and otherwise register the instance; frames >= R keep it only when
    registered."""
    registered, out = False, []
    for t, v in enumerate(vis_seq):
        if t < R:
            out.append(v != 1)
            registered |= v != 1
        else:
            out.append(registered)
    return out


def test_visibility_window_seen_then_level1_then_seen_masks():
    """One car seen (level 3), then level 1, then seen (level 4) in the past / present frames, then level 1 twice
    in the future; R = 3, S = 5. The reference drops it at t = 1 only; the masks follow by hand."""
    R, S = 3, 5
    vis = np.array([3, 1, 4, 1, 1])
    assert _reference_rule_by_hand(vis.tolist(), R) == [True, False, True, True, True]
    frame = np.arange(S)
    keep = visibility_keep(vis, frame, np.ones(S, np.int64), R, min_visibility=2)
    # the car: 2 m long x 1 m wide, centred at (t, 0.5): x in [t - 1, t + 1] holds the cell centres t - 0.5 and
    # t + 0.5, i.e. cells i = t + 3, t + 4 (centre of cell i: i - 3.5); y in [0, 1] holds centre 0.5, j = 4
    centre = np.stack([frame, np.full(S, 0.5)], 1).astype(np.float64)
    n = int(keep.sum())
    masks = np.zeros((S, 8, 8), np.int64)
    rasterize_boxes(
        GRID,
        centre[keep],
        np.tile([[1.0, 2.0]], (n, 1)),
        np.zeros(n),
        np.ones(n, np.int64),
        out=masks,
        frame=frame[keep],
    )
    expect = np.zeros((S, 8, 8), np.int64)
    expect[0, 3:5, 4] = 1
    expect[2, 5:7, 4] = 1
    expect[3, 6:8, 4] = 1
    expect[4, 7, 4] = 1  # cell 8 is off the grid
    np.testing.assert_array_equal(masks, expect)
    assert masks[1].sum() == 0  # seen before and after, but level 1 in a past frame: dropped there


def test_instance_targets_centre_offset_flow():
    inst = np.zeros((2, 8, 8), dtype=np.int64)
    inst[0, 1:4, 1:3] = 1  # centroid (2, 1.5)
    inst[1, 3:6, 4:6] = 1  # centroid (4, 4.5): moved (+2, +3) cells
    inst[0, 6, 6] = 2  # vanishes at t=1: flow ignored
    tg = instance_targets(inst, sigma=1.0, ignore_index=255)
    off, flow, cen = tg["offset"], tg["flow"], tg["centerness"]
    assert off.shape == (2, 2, 8, 8) and cen.shape == (2, 1, 8, 8)
    np.testing.assert_allclose(off[0, :, 1, 1], [1.0, 0.5])
    np.testing.assert_allclose(off[0, :, 3, 2], [-1.0, -0.5])
    assert (off[0][:, inst[0] == 0] == 255).all()
    np.testing.assert_allclose(flow[0][:, inst[0] == 1].T, np.tile([2.0, 3.0], (6, 1)))
    assert (flow[0][:, inst[0] == 2] == 255).all()
    assert (flow[1] == 255).all()  # last frame has no next frame
    # centerness: exp(-d^2 / sigma^2) of the nearest centre; peaks next to the centroid
    assert cen[0, 0, 2, 1] == pytest.approx(np.exp(-0.25))
    assert cen[0, 0, 6, 6] == pytest.approx(1.0)
    assert cen[1, 0, 4, 4] == pytest.approx(np.exp(-0.25)) and cen[1, 0, 4, 5] == pytest.approx(np.exp(-0.25))
    assert cen[0, 0, 0, 7] == pytest.approx(max(np.exp(-(4 + 30.25)), np.exp(-(36 + 1))), abs=1e-6)


@settings(max_examples=30, deadline=None)
@given(
    cx=st.floats(-3, 3),
    cy=st.floats(-3, 3),
    yaw=st.floats(-3.2, 3.2),
    w=st.floats(0.5, 3),
    length=st.floats(0.5, 4),
)
def test_rasterization_is_point_in_polygon_on_cell_centres(cx, cy, yaw, w, length):
    from matplotlib.path import Path

    out = rasterize_boxes(GRID, np.array([[cx, cy]]), np.array([[w, length]]), np.array([yaw]), np.array([1]))
    corners = box_corners_2d(np.array([[cx, cy]]), np.array([[w, length]]), np.array([yaw]))[0]
    centres = GRID.cell_centers().reshape(-1, 2)
    inside = Path(corners).contains_points(centres, radius=1e-6) | Path(corners[::-1]).contains_points(
        centres, radius=1e-6
    )
    strict = Path(corners).contains_points(centres, radius=-1e-6) & Path(corners[::-1]).contains_points(
        centres, radius=-1e-6
    )
    got = out.reshape(-1) == 1
    # agree everywhere except possibly on cells whose centre lies within 1e-6 of an edge
    assert np.all(got[strict]) and not np.any(got & ~inside)


def test_depth_bins_nearest_point_per_feature_cell():
    # final 8x16 image from a 16x32 original (scale 0.5, no crop), features 2x4 (downsample 4)
    pts = np.array(
        [
            [2.0, 2.0, 5.2],  # -> (1, 1) final -> cell (0, 0), bin floor((5.2-2)/2) = 1
            [3.0, 3.0, 3.0],  # same cell, nearer -> bin 0
            [30.0, 14.0, 20.0],  # -> (15, 7) -> cell (1, 3): 20 m >= d_max 18 -> ignore
            [9.0, 9.0, 9.9],
        ],  # -> (4.5, 4.5) -> cell (1, 1), bin 3
        dtype=np.float32,
    )
    out = depth_bin_targets([pts], np.array([0.5]), np.zeros((1, 2)), (8, 16), (2, 4), [2.0, 18.0, 2.0], 255)
    expect = np.full((1, 2, 4), 255)
    expect[0, 0, 0] = 0
    expect[0, 1, 1] = 3
    np.testing.assert_array_equal(out, expect)


def test_depth_bins_with_crop_drop_points_cropped_away():
    pts = np.array([[5.0, 1.0, 4.0], [5.0, 6.0, 4.0]], dtype=np.float32)
    # scale 1, crop 4 rows from the top: v=1 is cropped away, v=6 -> 2 -> cell row 0 of 2x? features (4x8 image)
    out = depth_bin_targets(
        [pts], np.array([1.0]), np.array([[4.0, 0.0]]), (4, 8), (2, 4), [2.0, 10.0, 2.0], 255
    )
    expect = np.full((1, 2, 4), 255)
    expect[0, 1, 2] = 1
    np.testing.assert_array_equal(out, expect)
