"""A small generated tabletop world for tests, benchmarks and preset measurement (no robot needed).

Objects are coloured shapes (category = shape, instance = shape + colour + aspect) on a noisy
table. The labels depend on what the images show, so a network can learn them:
grasp success = object under the gripper and its extent across the jaws small enough at the
executed angle; push action = the object's displacement between before and after; poke
(slope, intercept) = the category's hardness and the object's size; views = the same object
in other poses and lighting.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from curiosity.workers.data.arrays import EvalData, TrainingData

SHAPES = ("disc", "square", "triangle", "bar", "cross", "ring")
HARDNESS = (0.2, 1.0, 0.6, 1.4, 0.8, 0.4)  # poke slope per category


@dataclass(frozen=True)
class Obj:
    category: int
    colour: tuple[int, int, int]
    aspect: float  # length / width for elongated shapes


def make_objects(n: int, rng: np.random.Generator) -> list[Obj]:
    return [
        Obj(
            i % len(SHAPES),
            tuple(int(c) for c in rng.integers(40, 256, 3)),
            float(rng.uniform(1.0, 1.6)),
        )
        for i in range(n)
    ]


def _outline(obj: Obj, r: float) -> np.ndarray:
    """Unrotated outline (K, 2) around the origin, radius ~r."""
    shape = SHAPES[obj.category]
    if shape in ("disc", "ring"):
        t = np.linspace(0, 2 * np.pi, 24, endpoint=False)
        return np.stack([r * obj.aspect * np.cos(t), r * np.sin(t)], 1)
    if shape == "square":
        return np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]]) * r * 0.8 * np.array([obj.aspect, 1])
    if shape == "triangle":
        t = np.array([0, 2 * np.pi / 3, 4 * np.pi / 3]) - np.pi / 2
        return np.stack([r * np.cos(t), r * np.sin(t)], 1)
    if shape == "bar":
        return np.array([[-1.6, -0.35], [1.6, -0.35], [1.6, 0.35], [-1.6, 0.35]]) * r * obj.aspect
    a, b = 1.2 * r, 0.35 * r  # cross
    return np.array(
        [
            [-a, -b],
            [-b, -b],
            [-b, -a],
            [b, -a],
            [b, -b],
            [a, -b],
            [a, b],
            [b, b],
            [b, a],
            [-b, a],
            [-b, b],
            [-a, b],
        ]
    )


def _rot(angle_deg: float) -> np.ndarray:
    t = np.deg2rad(angle_deg)
    return np.array([[np.cos(t), -np.sin(t)], [np.sin(t), np.cos(t)]])


def render(
    obj: Obj, size: int, centre, angle: float, r: float, rng: np.random.Generator
) -> np.ndarray:
    base = rng.uniform(90, 150)
    img = np.clip(rng.normal(base, 12, (size, size, 3)), 0, 255).astype(np.uint8)
    pts = (_outline(obj, r) @ _rot(angle).T + np.asarray(centre)).astype(np.int32)
    light = rng.uniform(0.75, 1.15)
    colour = tuple(int(min(255, c * light)) for c in obj.colour)
    cv2.fillPoly(img, [pts], colour, lineType=cv2.LINE_AA)
    if SHAPES[obj.category] == "ring":
        cv2.circle(
            img, tuple(int(c) for c in centre), int(r * 0.5), (int(base),) * 3, -1, cv2.LINE_AA
        )
    return img


def extent_across(obj: Obj, r: float, angle_obj: float, theta_grip: float) -> float:
    """Width of the object along the gripper's closing direction."""
    pts = _outline(obj, r) @ _rot(angle_obj).T
    d = np.array([np.cos(np.deg2rad(theta_grip)), np.sin(np.deg2rad(theta_grip))])
    proj = pts @ d
    return float(proj.max() - proj.min())


def make_training_data(objects: list[Obj], n: int, size: int, seed: int = 0) -> TrainingData:
    """n examples per task (identity: n // 2 interactions of two views)."""
    rng = np.random.default_rng(seed)
    S, c = size, (size - 1) / 2
    pick = lambda: objects[int(rng.integers(len(objects)))]
    g_img, g_bin, g_ok = [], [], []
    for _ in range(n):
        o, r, ang = pick(), S * rng.uniform(0.12, 0.2), rng.uniform(0, 180)
        off = (
            rng.normal(0, S * 0.05, 2)
            if rng.random() < 0.8
            else rng.uniform(0.3, 0.45, 2) * S * rng.choice([-1, 1], 2)
        )
        b = int(rng.integers(18))
        ok = np.linalg.norm(off) < S * 0.12 and extent_across(o, r, ang, b * 10.0) < S * 0.36
        g_img.append(render(o, S, (c + off[0], c + off[1]), ang, r, rng))
        g_bin.append(b)
        g_ok.append(ok)
    p_a, p_b, p_act = [], [], []
    for _ in range(n):
        o, r, ang = pick(), S * rng.uniform(0.12, 0.18), rng.uniform(0, 180)
        p0 = rng.uniform(0.3, 0.7, 2) * S
        p1 = np.clip(p0 + rng.normal(0, 0.12, 2) * S, 0.2 * S, 0.8 * S)
        p_a.append(render(o, S, p0, ang, r, rng))
        p_b.append(render(o, S, p1, ang + rng.normal(0, 10), r, rng))
        start = p0 - (p1 - p0) / (np.linalg.norm(p1 - p0) + 1e-6) * r
        p_act.append([*(start / S * 0.6), *(p1 / S * 0.6), rng.uniform(0.01, 0.05)])  # metres
    k_img, k_y = [], []
    for _ in range(n):
        o, r = pick(), S * rng.uniform(0.1, 0.22)
        k_img.append(render(o, S, rng.uniform(0.35, 0.65, 2) * S, rng.uniform(0, 180), r, rng))
        k_y.append([HARDNESS[o.category] + rng.normal(0, 0.05), r / S * 5 + rng.normal(0, 0.05)])
    v_img, v_grp = [], []
    for g in range(n // 2):
        o = pick()
        for _ in range(2):
            v_img.append(_view(o, S, rng))
            v_grp.append(g)
    return TrainingData(
        grasp_patches=np.stack(g_img),
        grasp_bins=np.array(g_bin),
        grasp_success=np.array(g_ok),
        push_before=np.stack(p_a),
        push_after=np.stack(p_b),
        push_actions=np.array(p_act, np.float64),
        poke_images=np.stack(k_img),
        poke_targets=np.array(k_y, np.float64),
        identity_images=np.stack(v_img),
        identity_groups=np.array(v_grp),
    )


def _view(o: Obj, S: int, rng: np.random.Generator) -> np.ndarray:
    return render(
        o, S, rng.uniform(0.35, 0.65, 2) * S, rng.uniform(0, 180), S * rng.uniform(0.13, 0.2), rng
    )


def make_eval_data(
    objects: list[Obj], views: int, size: int, seed: int = 1, tasks_n: int = 0
) -> EvalData:
    """`views` images of every object; optionally held-out task examples of the same objects."""
    rng = np.random.default_rng(seed)
    imgs, ids, cats, vs = [], [], [], []
    for i, o in enumerate(objects):
        for v in range(views):
            imgs.append(_view(o, size, rng))
            ids.append(i)
            cats.append(o.category)
            vs.append(v)
    tasks = make_training_data(objects, tasks_n, size, seed + 7) if tasks_n else None
    return EvalData(np.stack(imgs), np.array(ids), np.array(cats), np.array(vs), tasks)
