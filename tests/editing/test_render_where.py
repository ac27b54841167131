"""render_where renders the set only around the pixels asked for, and there as rendering the whole window would."""

from __future__ import annotations

import numpy as np

from services.editing.layers import render_where, render_window
from services.nerf.export import CameraRender
from shared.synthetic.render import PinholeCamera

W, H = 200, 120
CAMERA = PinholeCamera(np.array([[150.0, 0, W / 2], [0, 150.0, H / 2], [0, 0, 1]]), np.eye(4), W, H)


def _counting_renderer(rendered: list[int]):
    """A stand-in set whose colour and depth are each pixel's ray (the same pixel gives the same value whatever
    window it is rendered in); `rendered` collects the pixels asked for."""

    def render(K, c2w, width, height) -> CameraRender:
        rendered.append(width * height)
        v, u = np.mgrid[0:height, 0:width] + 0.5
        x, y = (u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1]
        rgb = np.stack([np.rint(100 + 200 * x), np.rint(100 + 200 * y), np.full_like(x, 7)], -1)
        return CameraRender(rgb=np.clip(rgb, 0, 255).astype(np.uint8), depth=(2.0 + x + y).astype(np.float32))

    return render


def test_render_where_renders_only_around_the_wanted_pixels():
    window = (20, 10, 180, 110)
    h, w = window[3] - window[1], window[2] - window[0]
    wanted = np.zeros((h, w), bool)
    wanted[:, 5:20] = True  # an L: a tall bar and a foot, the window's other corner left out
    wanted[80:, 5:150] = True
    full_px: list[int] = []
    full = render_window(_counting_renderer(full_px), CAMERA, window)
    some_px: list[int] = []
    view, done = render_where(_counting_renderer(some_px), CAMERA, window, wanted, band_px=16)
    assert done[wanted].all()
    assert sum(some_px) < 0.5 * sum(full_px) and not done[:60, 60:].any()
    np.testing.assert_array_equal(view.rgb[done], full.rgb[done])
    np.testing.assert_allclose(view.depth[done], full.depth[done], rtol=1e-6)
    assert (view.depth[~done] == 0).all()


def test_render_where_bridges_small_gaps_only():
    window = (0, 0, W, H)
    wanted = np.zeros((H, W), bool)
    wanted[:16, [10, 20, 150]] = True  # a gap of 10 px (bridged) and one of 130 (two runs)
    px: list[int] = []
    _, done = render_where(_counting_renderer(px), CAMERA, window, wanted, band_px=16)
    assert len(px) == 2 and done[:16, 10:21].all() and not done[:16, 21:150].any()


def test_render_where_at_a_coarser_resolution_stays_within_a_rendered_pixel_of_the_whole_window():
    """As the removal calls it (1/2 to 1/8 resolution): each band is rendered and upsampled on its own, so at its
    seams it may differ from the whole window rendered at once, but by no more than the set changes over one
    rendered pixel (here 4 px: 0.027 in depth and 5.3 in colour per axis)."""
    window = (20, 10, 180, 110)
    h, w = window[3] - window[1], window[2] - window[0]
    wanted = np.zeros((h, w), bool)
    wanted[:, 5:20] = True
    wanted[80:, 5:150] = True
    full = render_window(_counting_renderer([]), CAMERA, window, 4.0)
    view, done = render_where(_counting_renderer([]), CAMERA, window, wanted, 4.0, band_px=16)
    assert done[wanted].all() and not done[:60, 60:].any()
    assert np.abs(view.depth[done] - full.depth[done]).max() <= 2 * 0.027
    assert np.abs(view.rgb[done].astype(int) - full.rgb[done].astype(int)).max() <= 2 * 5.4
