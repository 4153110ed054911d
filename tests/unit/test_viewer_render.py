"""The viewer's virtual view: a shaded render of the map at a pose (the Y airway of
tests/conftest.py, seen from inside the trachea)."""

from __future__ import annotations

import cv2
import numpy as np

from breathvl.airway.map import AirwayMap
from breathvl.geometry import Intrinsics
from services.gateway.viewer.render import VirtualView

# camera x = world x, camera z (optical axis) = world -z (down the trachea), y = z cross x
DOWN_THE_TRACHEA = np.array([[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]])


def test_the_near_wall_is_bright_and_the_far_lumen_dark(small_map: AirwayMap) -> None:
    # 90 degree field of view from (0, 0, 35), 35 mm above the carina, trachea radius 5,
    # white at 8 mm head-on: the centre ray reaches the carina (35 mm: 64/35^2 -> at most
    # 0.26 after gamma 2.2), the rays at the middle of the image's edges meet the wall at
    # ~7 mm, 45 degrees (64 cos45/49 -> 0.96), the corners' at ~6 mm (saturated)
    k = Intrinsics(fx=100.0, fy=100.0, cx=100.0, cy=100.0, width=200, height=200)
    view = VirtualView(small_map, k, width=120)
    img = view.image(DOWN_THE_TRACHEA, np.array([0.0, 0.0, 35.0]))
    assert img.shape == (120, 120, 3) and img.dtype == np.uint8
    red = img[..., 0].astype(float)
    centre = red[50:70, 50:70].mean()
    border = np.concatenate([red[:6].ravel(), red[-6:].ravel(), red[:, :6].ravel(),
                             red[:, -6:].ravel()]).mean()
    assert centre < 0.27 * 255 and border > 0.85 * 255
    assert (img[..., 0] >= img[..., 1]).all()  # the mucosa tint


def test_the_jpeg_decodes_to_the_image(small_map: AirwayMap) -> None:
    k = Intrinsics(fx=100.0, fy=100.0, cx=100.0, cy=75.0, width=200, height=150)
    view = VirtualView(small_map, k, width=80)
    pose = (DOWN_THE_TRACHEA, np.array([0.0, 0.0, 30.0]))
    back = cv2.cvtColor(cv2.imdecode(np.frombuffer(view.jpeg(*pose), np.uint8),
                                     cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
    img = view.image(*pose)
    assert back.shape == img.shape == (60, 80, 3)
    assert np.abs(back.astype(int) - img.astype(int)).mean() < 6
