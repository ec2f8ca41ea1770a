"""The grasp map drawn over its image (POST /graspmap?format=png), for a person to read.

The best angle's probabilities are a heatmap (viridis) over the part of the image the map covers;
the margin it does not cover (a grasp centred there would need a patch reaching past the image's
edge) is greyed and hatched, with a border around the covered part, so that it never reads as a
probability of 0. A colour bar beside the image gives the scale, 0 to 1 with ticks, the angle, and
the hatching's meaning; the best grasp is drawn as a gripper. Small images are drawn at an integer
multiple of their size (the short side at least MIN_SIDE pixels) so that the legend can be read."""

import math
from dataclasses import dataclass, field

import cv2
import numpy as np

MIN_SIDE = 256
COLORMAP = cv2.COLORMAP_VIRIDIS
HEAT_ALPHA = 0.55  # the heatmap's weight over the image
TICKS = (0.0, 0.25, 0.5, 0.75, 1.0)
FONT = cv2.FONT_HERSHEY_SIMPLEX
INK, PAPER, HATCH = (20, 20, 20), (255, 255, 255), (70, 70, 70)


@dataclass
class Legend:
    """Where the overlay drew what, in the output's pixels: what a test (or a client) can check."""

    scale: int  # output pixels per image pixel
    covered: tuple[int, int, int, int]  # x0, y0, x1, y1 (exclusive) of the region the map covers
    bar: tuple[int, int, int, int]  # the colour bar, p = 1 at its top row, 0 at its bottom row
    ticks: list[tuple[float, str, tuple[int, int]]] = field(
        default_factory=list
    )  # (p, label, text origin)
    font_scale: float = 0.5
    thickness: int = 1


def colour_of(p: np.ndarray | float) -> np.ndarray:
    """BGR colour(s) of probability p in [0, 1] under the overlay's colour map."""
    p = np.clip(np.asarray(p, np.float64), 0, 1)
    return cv2.applyColorMap(np.round(p * 255).astype(np.uint8).reshape(-1, 1), COLORMAP).reshape(
        *p.shape, 3
    )


def covered_box(result: dict, width: int, height: int) -> tuple[float, float, float, float]:
    """The part of the image (its pixels) the map covers: cell (i, j) stands for the point
    offset + stride * (j, i) and the stride-wide square around it."""
    stride, offset = result["stride"], result["offset"]
    rows, cols = result["shape"][1], result["shape"][2]
    x0, y0 = offset - stride / 2, offset - stride / 2
    x1, y1 = offset + stride * (cols - 0.5), offset + stride * (rows - 0.5)
    return max(0.0, x0), max(0.0, y0), min(float(width), x1), min(float(height), y1)


def best_angle_map(result: dict) -> np.ndarray:
    """(rows, cols): the probabilities at the best grasp's angle, the map both pictures draw."""
    angle = result["angles_deg"].index(result["best"]["theta_deg"])
    return np.asarray(result["probabilities"], np.float64).reshape(result["shape"])[angle]


def render(image_rgb: np.ndarray, result: dict) -> tuple[np.ndarray, Legend]:
    """The overlay (BGR) and where its parts are."""
    best = result["best"]
    heat = best_angle_map(result)
    h, w = image_rgb.shape[:2]
    s = max(1, math.ceil(MIN_SIDE / min(h, w)))
    H, W = h * s, w * s
    bgr = cv2.cvtColor(image_rgb, cv2.COLOR_RGB2BGR)
    if s > 1:
        bgr = cv2.resize(bgr, (W, H), interpolation=cv2.INTER_LINEAR)

    # the margin: greyed, lightened and hatched
    grey = cv2.cvtColor(cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY), cv2.COLOR_GRAY2BGR)
    out = cv2.addWeighted(grey, 0.35, np.full_like(grey, 215), 0.65, 0)
    unit = max(1.0, H / 480)
    step = max(6, round(10 * unit))
    for k in range(-H, W, step):
        cv2.line(out, (k, H), (k + H, 0), HATCH, max(1, round(unit)), cv2.LINE_AA)

    # the covered region: the heatmap over the image
    cx0, cy0, cx1, cy1 = covered_box(result, w, h)
    X0, Y0, X1, Y1 = (round(v * s) for v in (cx0, cy0, cx1, cy1))
    if X1 > X0 and Y1 > Y0:
        # the whole map, cell (i, j) a stride-wide square centred on its point,
        # then cut to the image
        stride, offset = result["stride"], result["offset"]
        mx0, my0 = (offset - stride / 2) * s, (offset - stride / 2) * s
        full_w, full_h = (
            max(1, round(stride * s * heat.shape[1])),
            max(1, round(stride * s * heat.shape[0])),
        )
        full = cv2.resize(heat.astype(np.float32), (full_w, full_h), interpolation=cv2.INTER_LINEAR)
        ox, oy = X0 - round(mx0), Y0 - round(my0)
        part = np.zeros((Y1 - Y0, X1 - X0), np.float32)
        src = full[oy : oy + Y1 - Y0, ox : ox + X1 - X0]
        part[: src.shape[0], : src.shape[1]] = src
        colour = colour_of(part).astype(np.uint8)
        out[Y0:Y1, X0:X1] = cv2.addWeighted(
            bgr[Y0:Y1, X0:X1], 1 - HEAT_ALPHA, colour, HEAT_ALPHA, 0
        )
        t = max(1, round(unit))
        cv2.rectangle(out, (X0, Y0), (X1 - 1, Y1 - 1), INK, 3 * t)
        cv2.rectangle(out, (X0, Y0), (X1 - 1, Y1 - 1), PAPER, t)
    _draw_gripper(
        out,
        best["u"] * s,
        best["v"] * s,
        best["theta_deg"],
        size=max(12, min(H, W) // 6),
        thickness=max(1, round(unit)),
    )

    panel, legend = _legend(H, unit, best["theta_deg"])
    legend.scale, legend.covered = s, (X0, Y0, X1, Y1)
    legend.bar = (legend.bar[0] + W, legend.bar[1], legend.bar[2] + W, legend.bar[3])
    legend.ticks = [(p, text, (x + W, y)) for p, text, (x, y) in legend.ticks]
    return np.hstack([out, panel]), legend


def _text_size(text: str, fs: float, th: int) -> tuple[int, int]:
    (tw, tht), _ = cv2.getTextSize(text, FONT, fs, th)
    return tw, tht


def _legend(height: int, unit: float, theta_deg: float) -> tuple[np.ndarray, Legend]:
    """The panel right of the image: a title, the colour bar with its ticks, the hatching's key."""
    fs, th = 0.45 * unit, max(1, round(unit))
    pad, bar_w, tick_len = round(10 * unit), round(16 * unit), round(5 * unit)
    lines = ["p(success)", f"at {theta_deg:g} deg"]
    key = ["not covered", "by the map"]
    labels = [f"{p:g}" for p in TICKS]
    line_h = _text_size("Ag", fs, th)[1] + round(7 * unit)
    widths = [_text_size(t, fs, th)[0] for t in lines + key]
    label_w = max(_text_size(t, fs, th)[0] for t in labels)
    panel_w = max(max(widths), bar_w + tick_len + 4 + label_w) + 2 * pad
    panel = np.full((height, panel_w, 3), PAPER, np.uint8)
    y = pad + line_h - round(5 * unit)
    for text in lines:
        cv2.putText(panel, text, (pad, y), FONT, fs, INK, th, cv2.LINE_AA)
        y += line_h
    bar_top = y
    bar_bottom = height - pad - 2 * line_h - bar_w - round(6 * unit)
    if bar_bottom - bar_top < 40:  # a short image: the key goes, the bar stays
        bar_bottom, key = height - pad, []
    column = colour_of(np.linspace(1, 0, bar_bottom - bar_top))
    panel[bar_top:bar_bottom, pad : pad + bar_w] = column[:, None, :]
    cv2.rectangle(panel, (pad, bar_top), (pad + bar_w - 1, bar_bottom - 1), INK, 1)
    legend = Legend(
        scale=1,
        covered=(0, 0, 0, 0),
        bar=(pad, bar_top, pad + bar_w, bar_bottom),
        font_scale=fs,
        thickness=th,
    )
    for p, text in zip(TICKS, labels):
        ty = round(bar_bottom - 1 - p * (bar_bottom - 1 - bar_top))
        cv2.line(panel, (pad + bar_w, ty), (pad + bar_w + tick_len, ty), INK, th)
        origin = (pad + bar_w + tick_len + 4, ty + _text_size(text, fs, th)[1] // 2)
        cv2.putText(panel, text, origin, FONT, fs, INK, th, cv2.LINE_AA)
        legend.ticks.append((p, text, origin))
    if key:
        ky = bar_bottom + round(10 * unit)
        swatch = np.full((bar_w, bar_w, 3), 215, np.uint8)
        for k in range(-bar_w, bar_w, max(4, round(6 * unit))):
            cv2.line(swatch, (k, bar_w), (k + bar_w, 0), HATCH, 1, cv2.LINE_AA)
        panel[ky : ky + bar_w, pad : pad + bar_w] = swatch
        cv2.rectangle(panel, (pad, ky), (pad + bar_w - 1, ky + bar_w - 1), INK, 1)
        y = ky + bar_w + line_h
        for text in key:
            cv2.putText(panel, text, (pad, y), FONT, fs, INK, th, cv2.LINE_AA)
            y += line_h
    return panel, legend


def heatmap(result: dict, width: int, height: int) -> np.ndarray:
    """The best angle's map at the input's own pixels, RGBA: each pixel the colour of the cell it
    falls in (cell (i, j) is the stride-wide square around offset + stride * (j, i)), alpha
    HEAT_ALPHA where the map covers the image and 0 in the margin it does not, so that a client
    can lay it over the image it sent as it is."""
    heat = best_angle_map(result)
    stride, offset = result["stride"], result["offset"]
    rows, cols = heat.shape
    j = np.floor((np.arange(width) - offset) / stride + 0.5).astype(int)
    i = np.floor((np.arange(height) - offset) / stride + 0.5).astype(int)
    inside = (i[:, None] >= 0) & (i[:, None] < rows) & (j[None, :] >= 0) & (j[None, :] < cols)
    cells = heat[np.clip(i, 0, rows - 1)][:, np.clip(j, 0, cols - 1)]
    out = np.zeros((height, width, 4), np.uint8)
    out[..., :3] = colour_of(cells)
    out[..., 3] = np.where(inside, round(255 * HEAT_ALPHA), 0)
    return out


def heatmap_png(result: dict, width: int, height: int) -> bytes:
    """`heatmap` as PNG bytes (BGRA, as OpenCV writes it: a PNG reader sees RGBA)."""
    ok, png = cv2.imencode(".png", heatmap(result, width, height))
    return png.tobytes()


def overlay_png(image_rgb: np.ndarray, result: dict) -> bytes:
    """The overlay as PNG bytes."""
    out, _ = render(image_rgb, result)
    ok, png = cv2.imencode(".png", out)
    return png.tobytes()


def _draw_gripper(
    img: np.ndarray, u: float, v: float, theta_deg: float, size: int, thickness: int = 1
) -> None:
    """Two jaws across the grasp axis, joined through the grasp point."""
    t = np.deg2rad(theta_deg)
    axis, across = np.array([np.cos(t), np.sin(t)]), np.array([-np.sin(t), np.cos(t)])
    centre = np.array([u, v])
    for side in (-1, 1):
        jaw = centre + side * axis * size / 2
        a, b = jaw - across * size / 4, jaw + across * size / 4
        cv2.line(
            img,
            tuple(np.round(a).astype(int)),
            tuple(np.round(b).astype(int)),
            (255, 255, 255),
            3 * thickness,
        )
    p, q = centre - axis * size / 2, centre + axis * size / 2
    cv2.line(
        img,
        tuple(np.round(p).astype(int)),
        tuple(np.round(q).astype(int)),
        (255, 255, 255),
        thickness,
    )
    cv2.circle(img, (round(u), round(v)), 3 * thickness, (0, 0, 255), -1)
