"""The grasp map drawn over its image: the best angle's probabilities as a heatmap, the best grasp
as a gripper (GET /graspmap?format=png)."""

import cv2
import numpy as np


def overlay_png(image_rgb: np.ndarray, result: dict) -> bytes:
    """The best angle's probability as a heatmap over the image, the best grasp drawn as a gripper."""
    best = result["best"]
    angle = result["angles_deg"].index(best["theta_deg"])
    heat = np.asarray(result["probabilities"])[angle]
    h, w = image_rgb.shape[:2]
    # cell (i, j) stands for the point offset + stride * (j, i): place the map there, then fill out
    stride, offset = result["stride"], result["offset"]
    map_w, map_h = round(stride * heat.shape[1]), round(stride * heat.shape[0])
    resized = cv2.resize((heat * 255).astype(np.uint8), (max(1, map_w), max(1, map_h)), interpolation=cv2.INTER_LINEAR)
    canvas = np.zeros((h, w), np.uint8)
    x0, y0 = max(0, round(offset - stride / 2)), max(0, round(offset - stride / 2))
    region = resized[: h - y0, : w - x0]
    canvas[y0 : y0 + region.shape[0], x0 : x0 + region.shape[1]] = region
    colour = cv2.applyColorMap(canvas, cv2.COLORMAP_JET)
    bgr = cv2.cvtColor(image_rgb, cv2.COLOR_RGB2BGR)
    out = cv2.addWeighted(bgr, 0.6, colour, 0.4, 0)
    _draw_gripper(out, best["u"], best["v"], best["theta_deg"], size=max(12, min(h, w) // 6))
    ok, png = cv2.imencode(".png", out)
    return png.tobytes()


def _draw_gripper(img: np.ndarray, u: float, v: float, theta_deg: float, size: int) -> None:
    """Two jaws across the grasp axis, joined through the grasp point."""
    t = np.deg2rad(theta_deg)
    axis, across = np.array([np.cos(t), np.sin(t)]), np.array([-np.sin(t), np.cos(t)])
    centre = np.array([u, v])
    for side in (-1, 1):
        jaw = centre + side * axis * size / 2
        a, b = jaw - across * size / 4, jaw + across * size / 4
        cv2.line(img, tuple(np.round(a).astype(int)), tuple(np.round(b).astype(int)), (255, 255, 255), 3)
    p, q = centre - axis * size / 2, centre + axis * size / 2
    cv2.line(img, tuple(np.round(p).astype(int)), tuple(np.round(q).astype(int)), (255, 255, 255), 1)
    cv2.circle(img, (round(u), round(v)), 3, (0, 0, 255), -1)
