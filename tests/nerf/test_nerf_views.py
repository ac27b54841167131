from __future__ import annotations

import numpy as np
from tests.nerf.nerf_testkit import look_at

from services.nerf.views import ViewSelectionConfig, count_mask_pixels, select_views
from shared.contracts.cameras import CameraFrame, CamerasFile


def _cameras() -> tuple[CamerasFile, dict[str, int], list[set[str]]]:
    rng = np.random.default_rng(0)
    frames, masks, clusters = [], {}, []
    K = [[50.0, 0, 16], [0, 50.0, 16], [0, 0, 1]]
    for c, (eye, target) in enumerate([([0, 0, -5], [0, 0, 0]), ([5, 0, 0], [0, 0, 0]), ([0, 0, -5], [5, 0, -5])]):
        names = set()
        for k in range(4):
            m = look_at(np.asarray(eye, float) + rng.normal(0, 0.05, 3), np.asarray(target, float))
            name = f"c{c}_{k}.png"
            frames.append(CameraFrame(image_name=name, width=32, height=32, intrinsics=K, camtoworld=m.tolist(), registered=True))
            masks[name] = int(rng.integers(10, 1000))
            names.add(name)
        clusters.append(names)
    frames.append(CameraFrame(image_name="unregistered.png", width=32, height=32))
    return CamerasFile(frames=frames), masks, clusters


def test_select_views_picks_the_least_masked_frame_per_cluster() -> None:
    cams, masks, clusters = _cameras()
    chosen = select_views(cams, masks, ViewSelectionConfig(num_views=3))
    assert len(chosen) == 3
    # clusters 0 and 2 share a position but look in different directions: direction separates them
    for names in clusters:
        picked = [n for n in chosen if n in names]
        assert picked == [min(names, key=lambda n: masks[n])]
    order = [f.image_name for f in cams.frames]
    assert chosen == sorted(chosen, key=order.index)


def test_select_views_defaults() -> None:
    cams, masks, _ = _cameras()
    assert len(select_views(cams, masks)) == 12  # min(n, 100): every registered frame
    assert len(select_views(cams, None, ViewSelectionConfig(num_views=5))) == 5


def test_count_mask_pixels(tmp_path) -> None:
    import cv2

    m = np.zeros((8, 8), np.uint8)
    m[:2, :3] = 255
    cv2.imwrite(str(tmp_path / "a.png"), m)
    cv2.imwrite(str(tmp_path / "custom.png"), np.full((8, 8), 255, np.uint8))
    counts = count_mask_pixels(tmp_path, ["a.jpg", "b.jpg", "c.jpg"], {"c.jpg": "custom.png"})
    assert counts == {"a.jpg": 6, "b.jpg": 0, "c.jpg": 64}
