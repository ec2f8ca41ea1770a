"""Grasp policies read off a grasp map (curiosity.robot.policy), the camera model that turns a
picked pixel into a point on the table, and the simulated robot trying a policy's grasp."""

import hashlib
import math

import numpy as np
import pybullet as p
import pytest

from curiosity.robot.policy import Pick, allowed_cells, cell_centres, choose
from curiosity.robot.sim.camera import View, pixel_to_table, table_to_pixel


def answer(
    probs: np.ndarray, stride: float = 16.0, offset: float = 53.0, model_id: str = "m-1"
) -> dict:
    """A map as /graspmap answers it: flat probabilities, row-major over shape."""
    a = probs.shape[0]
    return {
        "model_id": model_id,
        "angles_deg": [10.0 * k for k in range(a)],
        "stride": stride,
        "offset": offset,
        "shape": list(probs.shape),
        "probabilities": probs.ravel().tolist(),
    }


@pytest.fixture
def probs():
    return np.random.default_rng(0).uniform(0.0, 1.0, (18, 6, 7))


def test_greedy_without_exploration_picks_the_maps_argmax(probs):
    pick = choose("greedy", answer(probs), np.random.default_rng(1), explore=0.0)
    a, i, j = np.unravel_index(np.argmax(probs), probs.shape)
    assert (pick.angle, pick.row, pick.col) == (a, i, j) and not pick.explored and pick.on_object
    assert (pick.u, pick.v, pick.theta_deg) == (53.0 + 16 * j, 53.0 + 16 * i, 10.0 * a)
    assert pick.p == pytest.approx(probs[a, i, j])


def test_greedy_picks_the_best_allowed_cell(probs):
    allowed = np.zeros(probs.shape[1:], bool)
    allowed[2:4, 1:3] = True
    pick = choose("greedy", answer(probs), np.random.default_rng(1), allowed, explore=0.0)
    masked = np.where(allowed[None], probs, -1)
    assert (pick.angle, pick.row, pick.col) == np.unravel_index(np.argmax(masked), probs.shape)


def test_greedy_explores_its_share_uniformly_among_allowed_cells(probs):
    allowed = np.zeros(probs.shape[1:], bool)
    allowed[0, :3] = True
    rng = np.random.default_rng(2)
    picks = [
        choose("greedy", answer(probs), rng, allowed) for _ in range(2000)
    ]  # the default share: 0.1
    explored = [q for q in picks if q.explored]
    assert 0.08 < len(explored) / len(picks) < 0.12
    assert all(allowed[q.row, q.col] for q in picks)
    assert (
        len({(q.angle, q.col) for q in explored}) > 30
    )  # spread over the 54 candidates, not stuck on one
    best = max(probs[a, 0, j] for a in range(18) for j in range(3))
    assert all(q.p == pytest.approx(best) for q in picks if not q.explored)


def test_curious_picks_the_grasp_nearest_even_odds(probs):
    pick = choose("curious", answer(probs), np.random.default_rng(1))
    assert not pick.explored  # curious explores by itself: its default share is 0
    assert pick.p == pytest.approx(probs.flat[np.argmin(np.abs(probs - 0.5))])
    # ties: the first in row-major order (angle, row, column), as the server's `best`
    flat = np.full((18, 6, 7), 0.9)
    flat[4, 1, 2] = flat[2, 5, 5] = 0.45
    flat[3, 0, 0] = 0.55
    pick = choose("curious", answer(flat), np.random.default_rng(1))
    assert (pick.angle, pick.row, pick.col) == (2, 5, 5)


def test_a_map_with_no_allowed_cell_takes_any_and_says_so(probs):
    pick = choose(
        "greedy", answer(probs), np.random.default_rng(1), np.zeros((6, 7), bool), explore=0.0
    )
    assert not pick.on_object and pick.p == pytest.approx(probs.max())


def test_random_reads_no_map_and_bad_settings_are_refused(probs):
    with pytest.raises(ValueError, match="reads no grasp map"):
        choose("random", answer(probs), np.random.default_rng(0))
    with pytest.raises(ValueError, match="explore"):
        choose("greedy", answer(probs), np.random.default_rng(0), explore=1.5)
    with pytest.raises(ValueError, match="allowed"):
        choose("greedy", answer(probs), np.random.default_rng(0), np.ones((2, 2), bool))


def test_allowed_cells_read_the_mask_at_each_cells_centre():
    a = answer(np.zeros((18, 3, 4)), stride=10.0, offset=5.0)
    us, vs = cell_centres(a)
    assert us.tolist() == [5.0, 15.0, 25.0, 35.0] and vs.tolist() == [5.0, 15.0, 25.0]
    mask = np.zeros((40, 40), bool)
    mask[15, 25] = True
    assert allowed_cells(a, mask).tolist() == [
        [False] * 4,
        [False, False, True, False],
        [False] * 4,
    ]


def test_pixel_to_table_is_the_pinhole_model_pybullet_renders_with():
    view, w, h = View.top_down(0.03, -0.02, 0.24), 224, 160
    vm = np.asarray(p.computeViewMatrix(view.eye, view.target, view.up)).reshape(4, 4).T
    pm = np.asarray(p.computeProjectionMatrixFOV(view.fov_deg, w / h, 0.05, 3.0)).reshape(4, 4).T
    for x, y, z in [(0.03, -0.02, 0.0), (0.08, 0.01, 0.0), (-0.02, -0.06, 0.05), (0.1, 0.04, 0.02)]:
        clip = pm @ vm @ np.array([x, y, z, 1.0])
        ndc = clip[:3] / clip[3]
        u, v = (ndc[0] + 1) / 2 * w, (1 - ndc[1]) / 2 * h  # what PyBullet draws where
        # PyBullet's matrices are float32
        assert table_to_pixel(view, w, h, x, y, z) == pytest.approx((u, v), abs=1e-3)
        assert pixel_to_table(view, w, h, u, v, z) == pytest.approx((x, y), abs=1e-6)
    # the image centre is the view's point; at an object's top a pixel is nearer the axis (parallax)
    assert pixel_to_table(view, w, h, w / 2, h / 2) == pytest.approx((0.03, -0.02))
    far, near = pixel_to_table(view, w, h, w, h / 2), pixel_to_table(view, w, h, w, h / 2, z=0.05)
    assert near[0] - 0.03 == pytest.approx((far[0] - 0.03) * 0.45 / 0.5)
    assert far[0] - 0.03 == pytest.approx(0.12 * w / h)
    with pytest.raises(ValueError, match="top-down"):
        pixel_to_table(View.orbit((0, 0, 0), 0.3, 0.0, math.radians(45)), w, h, 1, 1)


# --- the simulated robot -------------------------------------------------------------------------


@pytest.fixture(scope="module")
def world():
    from curiosity.robot.sim.world import World

    w = World()
    yield w
    w.close()


def digest(record) -> str:
    return hashlib.sha256(
        record.json_bytes() + b"".join(im.data for im in record.images)
    ).hexdigest()


def test_the_random_policy_makes_the_records_it_always_made(world):
    from curiosity.robot.sim.collector import SimConfig, Task, collect

    # records of seed 3 as the sampler made them before policies existed: ids, bodies and bytes
    before = [
        "4fbc4ec86c218dacb43cbc3e7bdf5017da74c6f50b3fda65c2499a89355e7c96",
        "94fa3ba594c544dd02f7975a5d13589c1b8c0df2df33b6645cf2070071d508eb",
    ]
    records = [
        collect(world, SimConfig(seed=3, policy="random"), Task("grasp", i)) for i in range(2)
    ]
    assert [r.id for r in records] == [
        "74921607-6d98-599a-93ff-d67cffd06c34",
        "37ee58cd-b9bd-5b33-b1bd-8a38eb21ad30",
    ]
    assert [digest(r) for r in records] == before
    assert "policy" not in records[0].meta  # a record without meta.policy is the random sampler's


def test_a_greedy_grasp_runs_where_the_map_points_on_the_object(world):
    from curiosity.robot.sim.collector import SimConfig, Task, collect, record_id, task_rng
    from curiosity.robot.sim.grasp import GRASP_SPAN, grasp
    from curiosity.robot.sim.objects import get_object, train_objects

    probs = np.full((18, 8, 8), 0.2)
    probs[3, 4, 4], probs[7, 0, 0] = 0.9, 0.95  # (0, 0) is the image's corner: never on the object
    seen = []

    def maps(image: bytes) -> dict:
        seen.append(image)
        return answer(probs, model_id="model-a")

    cfg = SimConfig(seed=3, policy="greedy", explore=0.0)
    record = collect(world, cfg, Task("grasp", 0), maps)
    assert record.meta["policy"] == "greedy" and record.meta["model_id"] == "model-a"
    assert record.meta["p"] == 0.9 and record.meta["on_object"] and not record.meta["explored"]
    assert (record.body.u, record.body.v, record.body.theta_deg) == (117.0, 117.0, 30.0)
    assert record.images[0].data == seen[0]  # the image the map was asked about is the record's
    assert (
        record.id
        == record_id(cfg, Task("grasp", 0))
        != record_id(SimConfig(seed=3), Task("grasp", 0))
    )

    # the episode starts as the random sampler's (the same aim point), and the gripper goes to the
    # table point that the picked pixel shows at the object's top
    random = collect(world, SimConfig(seed=3), Task("grasp", 0))
    rng = task_rng(cfg, Task("grasp", 0))
    spec = get_object(train_objects()[int(rng.integers(len(train_objects())))])
    assert spec.object_id == record.object_id == random.object_id
    g = grasp(world, spec, rng, choose_grasp=lambda image, on_object: (117.0, 117.0, 30.0))
    aim = View.top_down(random.meta["x"], random.meta["y"], GRASP_SPAN)
    top = float(g.obj.aabb(world.client)[1][2])
    assert (g.x, g.y) == pytest.approx(pixel_to_table(aim, 224, 224, 117.0, 117.0, top), abs=1e-5)
    assert (round(g.x, 5), round(g.y, 5)) == (record.meta["x"], record.meta["y"])


def test_a_map_policy_needs_a_server_to_ask():
    from curiosity.robot.sim.collector import Collector, SimConfig

    with pytest.raises(ValueError, match="server to ask"):
        Collector(SimConfig(policy="curious"))
    with pytest.raises(ValueError, match="policy"):
        SimConfig(policy="clever")


def test_pick_is_plain_data():
    assert Pick(1.0, 2.0, 30.0, 0.5, 3, 0, 1, False, True).theta_deg == 30.0
