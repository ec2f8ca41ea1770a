"""The simulator's physics and data: grasp labels depend on the angle, pokes on the
material, runs on the seed."""

import json

import cv2
import numpy as np
import pytest

from curiosity.robot.records import KINDS
from curiosity.robot.sim import objects
from curiosity.robot.sim.camera import Lighting
from curiosity.robot.sim.collector import SimConfig, Task, collect
from curiosity.robot.sim.grasp import grasp
from curiosity.robot.sim.materials import MATERIALS
from curiosity.robot.sim.poke import PokeDiscarded, fit_line, poke
from curiosity.robot.sim.world import DropDiverged, World, narrowest_direction


@pytest.fixture(scope="module")
def world():
    w = World()
    yield w
    w.close()


def _narrowest(world, spec, seed):
    """The footprint direction of the object as the grasp episode with this seed will place it."""
    world.reset(np.random.default_rng(seed))
    obj = world.spawn(spec)
    return narrowest_direction(obj.world_points(world.client)[:, :2])


def _success_rates(world, family, n, seed0=0):
    ids = [i for i in objects.train_objects() if objects.get_object(i).category == family][:n]
    near, far = [], []
    pick = np.random.default_rng(seed0)
    for k, oid in enumerate(ids):
        spec = objects.get_object(oid)
        narrow = _narrowest(world, spec, [seed0, k])
        for offset, out in (
            (pick.uniform(-15, 15), near),
            (pick.choice([-1, 1]) * pick.uniform(75, 90), far),
        ):
            out.append(
                grasp(
                    world,
                    spec,
                    np.random.default_rng([seed0, k]),
                    theta_deg=(narrow + offset) % 180,
                ).success
            )
    return float(np.mean(near)), float(np.mean(far))


def test_grasp_success_depends_on_angle_for_elongated_boxes(world):
    near, far = _success_rates(
        world, "bar", 12
    )  # near ones can still fail: the point is off-centre
    assert near - far >= 0.4 and far <= 0.25, (near, far)


def test_most_random_grasps_fail_as_a_robots_first_attempts_do(world):
    pool = objects.train_objects()
    rng = np.random.default_rng(11)
    ok = [
        grasp(
            world,
            objects.get_object(pool[int(rng.integers(len(pool)))]),
            np.random.default_rng([11, k]),
            render=False,
        ).success
        for k in range(80)
    ]
    assert 0.2 <= np.mean(ok) <= 0.55, np.mean(ok)


def test_grasp_success_depends_on_angle_for_random_urdfs(world):
    near, far = _success_rates(world, objects.URDF_CATEGORY, 30)
    assert near - far >= 0.15, (near, far)


def test_poke_slopes_are_ordered_by_material(world):
    medians = []
    for material in MATERIALS:
        ids = [
            i
            for i in objects.train_objects()
            if i.startswith("box-") and objects.get_object(i).material == material
        ][:4]
        slopes = []
        for k, oid in enumerate(ids):
            try:
                slopes.append(
                    fit_line(
                        poke(world, objects.get_object(oid), np.random.default_rng([7, k])).series
                    )[0]
                )
            except PokeDiscarded:
                pass
        assert len(slopes) >= 2, material.name
        medians.append(float(np.median(slopes)))
    assert medians == sorted(medians) and medians[-1] > 5 * medians[0], medians


def test_poke_series_rises_to_the_threshold(world):
    r = poke(world, objects.get_object("box-001"), np.random.default_rng(3))
    depth, force = np.asarray(r.series).T
    assert np.all(np.diff(depth) > 0) and force[-1] >= 8.0 and len(r.series) >= 3


def test_a_poke_in_which_the_object_moves_is_discarded(world, monkeypatch):
    import curiosity.robot.sim.poke as poke_module

    spec = objects.get_object("box-001")
    kept = poke(world, spec, np.random.default_rng(3))  # the same press, within the bounds
    assert kept.series
    # the object always shifts a little under a soft press: with no slack at all
    # it must be discarded
    monkeypatch.setattr(poke_module, "MAX_SLIP", 0.0)
    monkeypatch.setattr(poke_module, "MAX_TILT_DEG", 0.0)
    with pytest.raises(PokeDiscarded, match="slipped or tilted"):
        poke(world, spec, np.random.default_rng(3))


def test_record_is_deterministic_for_a_seed(world):
    cfg = SimConfig(seed=11)
    tasks = [Task("grasp", 2), Task("push", 1), Task("poke", 0), Task("views", 0)]
    first = [collect(world, cfg, t) for t in tasks]
    other = World()
    try:
        collect(other, cfg, Task("grasp", 5))  # a different history must not matter
        again = [collect(other, cfg, t) for t in reversed(tasks)][::-1]
    finally:
        other.close()
    for a, b in zip(first, again):
        assert a.to_json() == b.to_json()
        assert [im.data for im in a.images] == [im.data for im in b.images]
    changed = collect(world, SimConfig(seed=12), tasks[0])
    assert changed.id != first[0].id and changed.images[0].data != first[0].images[0].data


def test_worker_processes_build_the_same_records():
    from curiosity.robot.sim.collector import Collector

    cfg = SimConfig(seed=4, width=96, height=96)
    tasks = [Task("grasp", 0), Task("poke", 1), Task("push", 2), Task("grasp", 3)]
    with Collector(cfg, 1) as one:
        here = {r.id: (r.to_json(), [im.data for im in r.images]) for r in one.run(tasks)}
    with Collector(cfg, 2) as two:
        there = {r.id: (r.to_json(), [im.data for im in r.images]) for r in two.run(tasks)}
    assert here == there and len(here) == 4


def test_split_keeps_eval_objects_out_of_training(world):
    train, held = set(objects.train_objects()), set(objects.eval_objects())
    assert not train & held and len(train) + len(held) == len(objects.all_object_ids())
    assert 0.07 < len(held) / len(objects.all_object_ids()) < 0.13
    # fixed by the id alone: the same today as when the data was collected
    assert len(held) == 250 and objects.eval_objects()[:3] == ("box-024", "bar-017", "cylinder-029")
    assert objects.split_of("urdf-000") == "eval" and objects.split_of("urdf-001") == "train"
    assert {objects.get_object(i).category for i in objects.eval_objects()[:8]} == {
        *objects.FAMILIES,
        objects.URDF_CATEGORY,
    }
    cfg = SimConfig(seed=5)
    for i in range(12):
        r = collect(world, cfg, Task(KINDS[i % 3], i))  # grasp, push, poke
        assert r.object_id in train and r.meta["split"] == "train"
    ev = collect(world, SimConfig(seed=5, n_eval_views=4), Task("eval", 3))
    assert ev.kind == "views" and ev.object_id in held and len(ev.images) == 4
    assert ev.meta == {
        "split": "eval",
        "category": objects.get_object(ev.object_id).category,
        "material": objects.get_object(ev.object_id).material.name,
    }


@pytest.mark.parametrize(
    "kind,roles",
    [
        ("grasp", ["image"]),
        ("push", ["image_before", "image_after"]),
        ("poke", ["image"]),
        ("views", ["view"] * 6),
        ("eval", ["view"] * 3),
    ],
)
def test_records_follow_the_wire_contract(world, kind, roles):
    from curiosity.service.interactions.schema import (
        check_images,
        parse_record,
    )  # the server's own schema

    r = collect(world, SimConfig(seed=2, width=160, height=128, n_eval_views=3), Task(kind, 0))
    doc = json.loads(r.json_bytes())
    wire_kind = "views" if kind == "eval" else kind
    body = {"views": set()}.get(wire_kind, {wire_kind})
    assert set(doc) == {"id", "kind", "robot_id", "object_id", "captured_at", "meta"} | body
    assert doc["kind"] == wire_kind and doc["captured_at"].endswith("Z")
    assert [im.role for im in r.images] == roles
    parsed = parse_record(doc)
    check_images(parsed, [im.role for im in r.images])
    for im in r.images:
        img = cv2.imdecode(np.frombuffer(im.data, np.uint8), cv2.IMREAD_COLOR)
        assert img.shape == (128, 160, 3) and im.data[:8] == b"\x89PNG\r\n\x1a\n"
    if kind == "grasp":
        assert (doc["grasp"]["u"], doc["grasp"]["v"]) == (80, 64) and 0 <= doc["grasp"][
            "theta_deg"
        ] < 180
    assert r.to_proto().WhichOneof("kind") == wire_kind


def test_grasp_success_depends_on_angle_for_boxes(world):
    near, far = _success_rates(world, "box", 12)
    assert near - far >= 0.25, (near, far)


def test_an_objects_look_tells_its_material_but_not_the_instance():
    from curiosity.robot.sim.looks import render_look

    specs = [objects.get_object(i) for i in objects.all_object_ids()[::7]]
    pattern_of = {}
    for s in specs:
        pattern_of.setdefault(s.material.name, set()).add(s.look.pattern)
    assert all(len(p) == 1 for p in pattern_of.values()) and len(
        {p.pop() for p in pattern_of.values()}
    ) == len(MATERIALS)
    # colours are shared: many objects of a material have the same base colour
    colours = [np.argmin(np.abs(np.asarray(objects.PALETTE) - s.look.color).sum(1)) for s in specs]
    assert max(np.bincount(colours)) > len(specs) / 12
    tex = render_look(objects.get_object("box-001").look)
    assert tex.shape == (128, 128, 3) and 0 <= tex.min() and tex.max() <= 1


def test_views_share_the_object_and_nothing_else(world):
    """Between two looks the table top, the light and the viewpoint change: a thumbnail of the
    background does not match two views of one object."""
    from curiosity.robot.sim.views import table_views

    ims = table_views(world, objects.get_object("box-001"), np.random.default_rng(0), 6)
    corners = np.array(
        [np.concatenate([im[:12, :12].mean((0, 1)), im[-12:, -12:].mean((0, 1))]) for im in ims]
    )
    spread = np.abs(corners[:, None] - corners[None]).mean(-1)[np.triu_indices(6, 1)]
    assert np.median(spread) > 15, spread  # grey levels: the tables differ


def test_a_drop_whose_physics_diverges_is_dropped_again(world):
    """Object urdf-168 makes the solver diverge on every drop (its height turns NaN while it
    settles): World.spawn says so, and the episode that drew it (the 108th grasp of seed 1) takes
    another object, drawn from the same stream; an episode's other figures stay finite."""
    import pybullet as p

    from curiosity.robot.sim.collector import task_rng

    cfg = SimConfig(seed=1)
    rng = task_rng(cfg, Task("grasp", 107))
    spec = objects.get_object(
        objects.train_objects()[int(rng.integers(len(objects.train_objects())))]
    )
    assert spec.object_id == "urdf-168"
    again = np.random.Generator(np.random.PCG64())
    again.bit_generator.state = rng.bit_generator.state
    world.reset(rng)
    first = world._drop(spec, None, None, True)  # the drop alone, as it was before the check
    assert not np.isfinite(
        p.getBasePositionAndOrientation(first.body, physicsClientId=world.client)[0]
    ).all()
    world.reset(again)
    with pytest.raises(DropDiverged, match="urdf-168"):
        world.spawn(spec)
    record = collect(world, cfg, Task("grasp", 107))
    assert record.object_id != "urdf-168" and record.meta["episode"] == 1
    assert np.isfinite([record.meta["x"], record.meta["y"]]).all()


def test_a_held_out_object_whose_distractor_diverges_is_still_viewed(world):
    """The 213th held-out object's views of seed 0 draw urdf-168 as a distractor (every drop of it
    diverges): another distractor is drawn, and the views are made."""
    record = collect(world, SimConfig(seed=0), Task("eval", 212))
    assert record.kind == "views" and len(record.images) == SimConfig().n_eval_views


def test_a_kelvin_world_lights_each_look_from_warm_to_cool_and_mild_stays_near_white():
    """SimConfig.light: "kelvin" draws a black body of 3,000-7,000 K (red over blue ~2.3 at
    3,000 K, ~0.95 at 7,000 K) and a wider white balance; "mild", the default, keeps every channel
    within 0.85-1. An unknown kind is refused by name."""
    rng = np.random.default_rng(0)
    mild = [Lighting.sample(rng) for _ in range(200)]
    kelvin = [Lighting.sample(rng, "kelvin") for _ in range(200)]
    assert all(0.85 <= c <= 1.0 for light in mild for c in light.color)
    warmth = [light.color[0] / light.color[2] for light in kelvin]
    assert min(warmth) < 1.2 and max(warmth) > 1.8, (min(warmth), max(warmth))
    assert max(max(light.tint) for light in kelvin) > 1.1 > max(max(x.tint) for x in mild)
    with pytest.raises(ValueError, match="light: 'disco'"):
        SimConfig(light="disco")
