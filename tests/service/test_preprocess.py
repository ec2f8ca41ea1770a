"""Pixels as the network sees them: crops, angle bins, normalization
(training and serving alike)."""

import numpy as np

from curiosity.service import preprocess


def test_crop_patch_centre_convention_and_borders():
    img = np.zeros((50, 60, 3), np.uint8)
    img[20, 30] = 255
    p = preprocess.crop_patch(img, u=30, v=20, patch_px=11)
    assert p.shape == (11, 11, 3) and p[5, 5, 0] == 255 and p.sum() == 3 * 255
    edge = preprocess.crop_patch(img, u=0, v=0, patch_px=21, out_size=7)
    assert edge.shape == (7, 7, 3)


def test_angle_bins():
    assert [preprocess.angle_bin(t) for t in (0, 4.9, 5, 15, 25, 90, 174, 175.5, 179.9)] == [
        0,
        0,
        1,
        2,
        3,
        9,
        17,
        0,
        0,
    ]


def test_normalize():
    x = np.full((2, 3, 4, 3), 255, np.uint8)
    y = preprocess.normalize(x)
    assert y.shape == (2, 3, 3, 4) and y.dtype == np.float32
    np.testing.assert_allclose(
        y[0, :, 0, 0], (1 - np.array(preprocess.MEAN)) / np.array(preprocess.STD), rtol=1e-6
    )
    assert preprocess.normalize(x[0]).shape == (3, 3, 4)
