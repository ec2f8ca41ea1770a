"""Grasp policies: which grasp to try, read off the served grasp map (`/graspmap`'s answer).

Pure: `choose(policy, answer, rng, allowed, explore)` is a function of the answer, the allowed
cells and the random stream, nothing else, so each rule can be tested on a hand-made map.

- `random`: today's sampler (robot/sim/grasp.py: the point aimed at the object's centre with
  an error, a uniform angle); it asks no map, so `choose` does not take it.
- `greedy`: the cell and angle of highest predicted success, except for a share `explore`
  (default 0.1) of attempts that take an allowed cell and angle uniformly at random: a robot that
  only ever tries what it believes best never learns that a grasp it rates low would succeed.
- `curious`: the cell and angle whose predicted success is nearest 0.5, where the model is least
  certain (uncertainty sampling). For a binary outcome the expected information of the label,
  the binary entropy H(p), is largest at p = 0.5, and so is the expected size of the logistic
  loss's gradient at the logit, E|y - p| = 2p(1 - p): the attempts whose outcome teaches the
  model most. Greedy attempts, once the model is confident, mostly confirm what it predicts.
  Its default exploration share is 0 (the rule explores by itself).

Ties go to the first candidate in the map's row-major order (angle, row, column), as the
server's `best` does. The map is `/graspmap`'s answer as REST and gRPC give it: `probabilities`
flat, row-major over `shape` = [angles, rows, cols]; cell (i, j) is the grasp centred at pixel
(offset + stride * j, offset + stride * i) of the request image, at angle `angles_deg[a]`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

POLICIES = ("random", "greedy", "curious")
MAP_POLICIES = ("greedy", "curious")  # those that read the map
DEFAULT_EXPLORE = {"greedy": 0.1, "curious": 0.0}


@dataclass(frozen=True)
class Pick:
    u: float  # pixels of the request image
    v: float
    theta_deg: float
    p: float  # the map's predicted success of this grasp
    angle: int  # the cell: index into angles_deg, row, column
    row: int
    col: int
    explored: bool  # drawn at random (the exploration share), not by the rule
    on_object: bool  # False when no allowed cell was in the map and any cell was taken


def probabilities(answer: dict) -> np.ndarray:
    """The map as an (angles, rows, cols) array."""
    shape = tuple(int(s) for s in answer["shape"])
    if len(shape) != 3:
        raise ValueError(f"graspmap: shape {list(shape)} is not [angles, rows, cols]")
    return np.asarray(answer["probabilities"], dtype=np.float64).reshape(shape)


def cell_centres(answer: dict) -> tuple[np.ndarray, np.ndarray]:
    """(u of each column, v of each row), in pixels of the request image."""
    _, rows, cols = (int(s) for s in answer["shape"])
    stride, offset = float(answer["stride"]), float(answer["offset"])
    return offset + stride * np.arange(cols), offset + stride * np.arange(rows)


def allowed_cells(answer: dict, mask: np.ndarray) -> np.ndarray:
    """(rows, cols) bool: the cells whose centre pixel is set in `mask` (H x W, e.g. the pixels
    that show the object)."""
    us, vs = cell_centres(answer)
    h, w = mask.shape[:2]
    cols = np.clip(np.rint(us).astype(int), 0, w - 1)
    rows = np.clip(np.rint(vs).astype(int), 0, h - 1)
    return np.asarray(mask, dtype=bool)[np.ix_(rows, cols)]


def choose(
    policy: str,
    answer: dict,
    rng: np.random.Generator,
    allowed: np.ndarray | None = None,
    explore: float | None = None,
) -> Pick:
    """The grasp `policy` tries, from the map `answer`, among the `allowed` cells ((rows, cols)
    bool; None: all). With no allowed cell every cell is a candidate (`Pick.on_object` False).
    One uniform draw from `rng` decides exploration whatever its share, then one more picks the
    cell when exploring."""
    if policy not in MAP_POLICIES:
        raise ValueError(
            f"policy: {policy!r} reads no grasp map (map policies: {', '.join(MAP_POLICIES)})"
        )
    share = DEFAULT_EXPLORE[policy] if explore is None else float(explore)
    if not 0.0 <= share <= 1.0:
        raise ValueError(f"explore: {share} is not a share in [0, 1]")
    probs = probabilities(answer)
    n_angles, rows, cols = probs.shape
    ok = np.ones((rows, cols), bool) if allowed is None else np.asarray(allowed, dtype=bool)
    if ok.shape != (rows, cols):
        raise ValueError(f"allowed: shape {ok.shape} is not the map's cells {(rows, cols)}")
    on_object = bool(ok.any())
    if not on_object:
        ok = np.ones((rows, cols), bool)
    candidates = np.flatnonzero(
        np.broadcast_to(ok, probs.shape)
    )  # row-major over (angle, row, col)
    explored = bool(rng.random() < share)
    if explored:
        flat = int(candidates[rng.integers(len(candidates))])
    else:
        p = probs.ravel()[candidates]
        score = p if policy == "greedy" else -np.abs(p - 0.5)
        flat = int(candidates[int(np.argmax(score))])  # argmax: the first of equals
    a, i, j = (int(x) for x in np.unravel_index(flat, probs.shape))
    us, vs = cell_centres(answer)
    return Pick(
        u=float(us[j]),
        v=float(vs[i]),
        theta_deg=float(answer["angles_deg"][a]),
        p=float(probs[a, i, j]),
        angle=a,
        row=i,
        col=j,
        explored=explored,
        on_object=on_object,
    )
