"""The grasp-map overlay, read back from its pixels: the colour bar runs 0 to 1 with its tick labels
drawn, the margin the map does not cover is greyed and hatched inside a border (not painted as a
probability of 0), and the covered part is the map's colour over the image."""

import cv2
import numpy as np
import pytest

from curiosity.service.serving import overlay

W, H = 200, 160  # an image no larger than the dashboard's queries: drawn at twice its size
STRIDE, OFFSET = 16.0, 40.0
ROWS, COLS = 5, 8  # covered: x 32 .. 160, y 32 .. 112 (image pixels)


def result(probs: np.ndarray) -> dict:
    a, i, j = np.unravel_index(probs.argmax(), probs.shape)
    angles = [10.0 * k for k in range(18)]
    best = {
        "u": OFFSET + STRIDE * j,
        "v": OFFSET + STRIDE * i,
        "theta_deg": angles[a],
        "p": float(probs.max()),
    }
    return {
        "angles_deg": angles,
        "stride": STRIDE,
        "offset": OFFSET,
        "shape": list(probs.shape),
        "probabilities": probs,
        "best": best,
        "top": [best],
    }


@pytest.fixture
def drawn():
    """A saturated red image; the best angle's map 0 on its left half and 1 on its right half."""
    image = np.zeros((H, W, 3), np.uint8)
    image[..., 0] = 230  # RGB red
    probs = np.full((18, ROWS, COLS), 0.1)
    probs[3, :, : COLS // 2] = 0.0
    probs[3, :, COLS // 2 :] = 1.0
    out, legend = overlay.render(image, result(probs))
    return image, out, legend


def saturation(px: np.ndarray) -> np.ndarray:
    px = px.astype(int)
    return px.max(-1) - px.min(-1)


def test_the_overlay_is_drawn_large_enough_to_read_with_a_panel_beside_it(drawn):
    _, out, legend = drawn
    assert legend.scale == 2  # the short side 160 px -> 320 px, at least overlay.MIN_SIDE
    assert out.shape[0] == 2 * H and out.shape[1] > 2 * W
    png = overlay.overlay_png(*_inputs())
    assert cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR).shape == out.shape


def _inputs():
    probs = np.random.default_rng(0).uniform(size=(18, ROWS, COLS))
    return np.full((H, W, 3), 128, np.uint8), result(probs)


def test_the_colour_bar_runs_from_1_at_the_top_to_0_at_the_bottom(drawn):
    _, out, legend = drawn
    x0, y0, x1, y1 = legend.bar
    column = out[y0:y1, (x0 + x1) // 2].astype(int)
    assert np.abs(column[1] - overlay.colour_of(1.0)).max() <= 3
    assert np.abs(column[-2] - overlay.colour_of(0.0)).max() <= 3
    for p in (0.25, 0.5, 0.75):
        y = round((y1 - 1) - p * (y1 - 1 - y0)) - y0
        assert np.abs(column[y] - overlay.colour_of(p)).max() <= 6, p
    assert y1 - y0 >= 150  # long enough to read a value off


def test_the_colour_bar_has_its_tick_labels_drawn(drawn):
    _, out, legend = drawn
    assert [label for _, label, _ in legend.ticks] == ["0", "0.25", "0.5", "0.75", "1"]
    x0, y0, x1, y1 = legend.bar
    ys = [origin[1] for _, _, origin in legend.ticks]
    assert ys == sorted(ys, reverse=True) and ys[0] > ys[-1] + 100  # 0 at the bottom, 1 at the top
    for _, label, (x, y) in legend.ticks:
        (tw, th), base = cv2.getTextSize(label, overlay.FONT, legend.font_scale, legend.thickness)
        box = out[y - th - 1 : y + base, x : x + tw + 1]
        # the label's own glyphs, drawn on white where the panel has them
        expected = np.full_like(box, 255)
        cv2.putText(
            expected,
            label,
            (0, th + 1),
            overlay.FONT,
            legend.font_scale,
            overlay.INK,
            legend.thickness,
            cv2.LINE_AA,
        )
        assert (box < 128).any(axis=-1).sum() >= 5, label  # ink, not an empty panel
        assert np.abs(box.astype(int) - expected.astype(int)).max() <= 1, label
        assert x > x1  # right of the bar


def test_the_uncovered_margin_is_hatched_grey_and_the_map_is_framed(drawn):
    _, out, legend = drawn
    X0, Y0, X1, Y1 = legend.covered
    assert (X0, Y0, X1, Y1) == (64, 64, 320, 224)  # the covered box in image pixels, times 2
    margin = np.concatenate(
        [
            out[: Y0 - 4, : 2 * W].reshape(-1, 3),
            out[Y1 + 4 : 2 * H, : 2 * W].reshape(-1, 3),
            out[Y0:Y1, : X0 - 4].reshape(-1, 3),
        ]
    )
    # grey (the red image loses its colour), not the colour of p = 0
    assert np.percentile(saturation(margin), 99) <= 12
    zero = overlay.colour_of(0.0).astype(int)
    assert np.abs(margin.astype(int) - zero).max(-1).min() > 40
    # hatched: dark lines on a light ground along every row of the margin
    row = out[10, : 2 * W].astype(int).mean(-1)
    assert row.max() - row.min() > 60 and ((row[1:] < 120) & (row[:-1] >= 120)).sum() >= 10
    # the border: a light line between two dark ones around the covered part
    for x in (X0 + 20, X1 - 20):
        col = out[Y0 - 1 : Y0 + 2, x].astype(int).mean(-1)
        assert col[0] < 60 and col[1] > 200 and col[2] < 60, col
    for y in (Y0 + 20, Y1 - 20):
        row = out[y, X0 - 1 : X0 + 2].astype(int).mean(-1)
        assert row[0] < 60 and row[1] > 200 and row[2] < 60, row


def test_the_covered_part_is_the_map_over_the_image(drawn):
    image, out, legend = drawn
    X0, Y0, X1, Y1 = legend.covered
    red = cv2.cvtColor(image[:1, :1], cv2.COLOR_RGB2BGR)[0, 0].astype(float)
    a = overlay.HEAT_ALPHA
    for p, x in ((0.0, X0 + 30), (1.0, X1 - 30)):  # well inside the left (0) and right (1) halves
        px = out[(Y0 + Y1) // 2 + 20, x].astype(float)
        want = (1 - a) * red + a * overlay.colour_of(p).astype(float)
        assert np.abs(px - want).max() <= 3, (p, px, want)
        assert saturation(px[None])[0] > 40  # coloured, unlike the margin


def test_a_map_that_covers_the_whole_image_has_no_margin():
    image = np.full((64, 64, 3), 90, np.uint8)
    probs = np.random.default_rng(1).uniform(size=(18, 4, 4))
    res = result(probs) | {"stride": 16.0, "offset": 8.0}
    _, legend = overlay.render(image, res)
    assert legend.covered == (0, 0, 64 * legend.scale, 64 * legend.scale)


def test_the_heatmap_lies_on_the_input_pixel_for_pixel():
    """format=heatmap: the image's own size; each covered pixel the colour of the cell around it,
    at the overlay's weight; the margin the map does not reach transparent."""
    probs = np.full((18, ROWS, COLS), 0.1)
    probs[3, :, : COLS // 2] = 0.0
    probs[3, :, COLS // 2 :] = 1.0
    png = overlay.heatmap_png(result(probs), W, H)
    rgba = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_UNCHANGED)
    assert rgba.shape == (H, W, 4)
    alpha = rgba[..., 3]
    # covered: cells' squares from offset - stride / 2 = 32 to 32 + 16 * cols =
    # 160 (x), 32 .. 112 (y)
    assert (alpha[32:112, 32:160] == round(255 * overlay.HEAT_ALPHA)).all()
    assert (
        (alpha[:32] == 0).all()
        and (alpha[112:] == 0).all()
        and (alpha[:, :32] == 0).all()
        and (alpha[:, 160:] == 0).all()
    )
    np.testing.assert_array_equal(rgba[60, 40, :3], overlay.colour_of(0.0))  # left half: p = 0
    np.testing.assert_array_equal(rgba[60, 150, :3], overlay.colour_of(1.0))  # right half: p = 1
    assert (rgba[60, 95, :3] == overlay.colour_of(0.0)).all() and (
        rgba[60, 96, :3] == overlay.colour_of(1.0)
    ).all()
