"""Turns numbered tasks into finished records, in this process or in a pool of worker processes.

A task is (kind, index). Everything about it comes from a random stream seeded by (seed, kind,
index), and every episode starts from a reset world, so record i of a kind is the same whichever
process builds it and whatever it built before. Its id is derived the same way, and its
`captured_at` is a simulated clock (SIM_EPOCH + seed days + index seconds), so a re-collected record
is byte-identical: a robot that restarts and collects again sends duplicates, never conflicts.

Kinds: grasp, push, poke, views (training objects only), eval (views of held-out objects) and
heldout (a grasp of a held-out object, to measure a policy: meta split "eval", never trained on).

Grasps follow `SimConfig.policy` (curiosity.robot.policy): `random` is the sampler of
curiosity.robot.sim.grasp, and its records are what they always were; `greedy` and `curious` send
the grasp image to the server's grasp map (`maps`, a function of PNG bytes to `/graspmap`'s
answer) and try the grasp the rule picks among the cells on the object. Such a record depends on
the served model too, so its id names the policy and exploration share: a seed collected with
another policy is other records, and a seed collected again under another model conflicts
(collect each round with a seed of its own).
"""

from __future__ import annotations

import multiprocessing as mp
import time
from collections import deque
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from dataclasses import dataclass
from datetime import datetime, timedelta, timezone
from typing import TYPE_CHECKING

import numpy as np

from curiosity.robot.policy import DEFAULT_EXPLORE, MAP_POLICIES, POLICIES, allowed_cells, choose
from curiosity.robot.records import Grasp, Image, Poke, Push, Record, stable_id
from curiosity.robot.sim.camera import LIGHTS, Light, png
from curiosity.robot.sim.grasp import grasp
from curiosity.robot.sim.objects import eval_objects, get_object, train_objects
from curiosity.robot.sim.poke import PokeDiscarded, poke
from curiosity.robot.sim.push import push
from curiosity.robot.sim.views import eval_views, table_views
from curiosity.robot.sim.world import DropDiverged, World

if TYPE_CHECKING:
    from curiosity.robot.transports import GraspMaps

KIND_CODES = {"grasp": 1, "push": 2, "poke": 3, "views": 4, "eval": 5, "heldout": 6}
POLICY_KINDS = ("grasp", "heldout")  # the tasks a grasp policy chooses for
POLICY_STREAM = 7  # the policy's own random stream (exploration), apart from the episode's
SIM_EPOCH = datetime(2026, 1, 1, tzinfo=timezone.utc)
POKES_PER_OBJECT = 3  # tries on one object before the robot moves on to another


@dataclass(frozen=True)
class Task:
    kind: str
    index: int


@dataclass(frozen=True)
class SimConfig:
    seed: int = 0
    robot_id: str = "sim-1"
    width: int = 224
    height: int = 224
    n_views: int = 6
    n_eval_views: int = 6
    policy: str = "random"  # curiosity.robot.policy.POLICIES
    explore: float | None = None  # the map policies' exploration share (None: the policy's default)
    # how each look's light colour is drawn (curiosity.robot.sim.camera.LIGHTS)
    light: Light = "mild"

    def __post_init__(self) -> None:
        if self.policy not in POLICIES:
            raise ValueError(f"policy: {self.policy!r} is not one of {', '.join(POLICIES)}")
        if self.light not in LIGHTS:
            raise ValueError(f"light: {self.light!r} is not one of {', '.join(LIGHTS)}")
        if self.explore is not None and not 0.0 <= self.explore <= 1.0:
            raise ValueError(f"explore: {self.explore} is not a share in [0, 1]")

    @property
    def explore_share(self) -> float:
        return (
            DEFAULT_EXPLORE.get(self.policy, 0.0) if self.explore is None else float(self.explore)
        )


@dataclass(frozen=True)
class Asking:
    """Where a map policy asks for grasp maps (curiosity.robot.transports.GraspMaps), and how long
    it retries a server that does not answer (503 while no model is served, connection errors)."""

    url: str | None
    key: str
    grpc_target: str | None = None
    retry_for: float = 60.0

    def connect(self) -> Maps:
        from curiosity.robot.transports import GraspMaps

        return Maps(GraspMaps(self.url, self.key, self.grpc_target), self.retry_for)


class Maps:
    """Asking's connection: called with an image, its grasp map, asked again while the server
    does not answer for at most `retry_for` s; `close` ends it."""

    def __init__(self, maps: GraspMaps, retry_for: float):
        self._maps, self.retry_for = maps, retry_for

    def __call__(self, image: bytes) -> dict:
        from curiosity.robot.transports import TransientError

        deadline, delay = time.monotonic() + self.retry_for, 0.1
        while True:
            try:
                return self._maps.ask(image)
            except TransientError:
                if time.monotonic() > deadline:
                    raise
                time.sleep(delay)
                delay = min(2 * delay, 5.0)

    def close(self) -> None:
        self._maps.close()


def task_rng(cfg: SimConfig, task: Task) -> np.random.Generator:
    return np.random.default_rng([cfg.seed, KIND_CODES[task.kind], task.index])


def record_id(cfg: SimConfig, task: Task) -> str:
    if cfg.policy != "random" and task.kind in POLICY_KINDS:
        return stable_id(
            "sim", cfg.robot_id, cfg.seed, task.kind, task.index, cfg.policy, cfg.explore_share
        )
    return stable_id("sim", cfg.robot_id, cfg.seed, task.kind, task.index)


def _captured_at(cfg: SimConfig, task: Task) -> datetime:
    return SIM_EPOCH + timedelta(
        days=cfg.seed % 3650, seconds=task.index, milliseconds=100 * KIND_CODES[task.kind]
    )


def _grasp(
    world: World,
    cfg: SimConfig,
    task: Task,
    spec,
    rng: np.random.Generator,
    maps: Callable[[bytes], dict] | None,
) -> tuple:
    """One grasp episode by the config's policy: (GraspResult, what the record's meta adds)."""
    if cfg.policy not in MAP_POLICIES:
        return grasp(world, spec, rng), {}
    if maps is None:
        raise ValueError(f"policy {cfg.policy}: a server to ask for grasp maps is needed (Asking)")
    policy_rng = np.random.default_rng([cfg.seed, KIND_CODES[task.kind], task.index, POLICY_STREAM])
    told: dict = {}

    def choose_grasp(image: np.ndarray, on_object: np.ndarray) -> tuple[float, float, float]:
        answer = maps(png(image))
        pick = choose(
            cfg.policy, answer, policy_rng, allowed_cells(answer, on_object), cfg.explore_share
        )
        told.update(
            policy=cfg.policy,
            model_id=answer["model_id"],
            p=round(pick.p, 5),
            explored=pick.explored,
            on_object=pick.on_object,
        )
        return pick.u, pick.v, pick.theta_deg

    return grasp(world, spec, rng, choose_grasp=choose_grasp), told


def collect(
    world: World, cfg: SimConfig, task: Task, maps: Callable[[bytes], dict] | None = None
) -> Record:
    """Runs episodes until one yields a record for the task (discarded pokes, dropped objects and
    drops whose physics diverged retry).
    `maps`: how a map policy asks for the grasp map of an image (Asking.connect)."""
    rng = task_rng(cfg, task)
    world.camera.width, world.camera.height = cfg.width, cfg.height
    train = train_objects()
    if task.kind == "heldout":
        spec = get_object(eval_objects()[task.index % len(eval_objects())])
        g, told = _grasp(world, cfg, task, spec, rng, maps)
        meta = {
            "split": "eval",
            "category": spec.category,
            "material": spec.material.name,
            "seed": cfg.seed,
            "x": round(g.x, 5),
            "y": round(g.y, 5),
            **told,
        }
        body = Grasp(u=g.u, v=g.v, theta_deg=g.theta_deg, success=g.success)
        return _record(cfg, task, "grasp", spec, [Image("image", png(g.image))], body, meta)
    if task.kind == "eval":
        spec = get_object(eval_objects()[task.index % len(eval_objects())])
        images = [Image("view", png(im)) for im in eval_views(world, spec, rng, cfg.n_eval_views)]
        return _record(
            cfg,
            task,
            "views",
            spec,
            images,
            None,
            {"split": "eval", "category": spec.category, "material": spec.material.name},
        )
    for episode in range(1000):
        try:
            record = _episode(world, cfg, task, rng, maps, train, episode)
        except DropDiverged:  # another object, drawn from the same stream
            continue
        if record is not None:
            return record
    raise RuntimeError(f"{task}: no episode produced a record")


def _episode(
    world: World, cfg: SimConfig, task: Task, rng: np.random.Generator, maps, train, episode: int
) -> Record | None:
    """One episode of a training-split task on an object drawn from `rng`: its record, or None
    when it yields none (every poke discarded)."""
    spec = get_object(train[int(rng.integers(len(train)))])
    meta = {
        "split": "train",
        "category": spec.category,
        "material": spec.material.name,
        "seed": cfg.seed,
        "episode": episode,
    }
    if task.kind == "grasp":
        g, told = _grasp(world, cfg, task, spec, rng, maps)
        body = Grasp(u=g.u, v=g.v, theta_deg=g.theta_deg, success=g.success)
        meta.update(x=round(g.x, 5), y=round(g.y, 5), **told)
        return _record(cfg, task, "grasp", spec, [Image("image", png(g.image))], body, meta)
    if task.kind == "push":
        pushed = push(world, spec, rng)
        moved = Push(
            x_start=round(pushed.x_start, 5),
            y_start=round(pushed.y_start, 5),
            x_final=round(pushed.x_final, 5),
            y_final=round(pushed.y_final, 5),
            z_height=round(pushed.z_height, 5),
        )
        images = [
            Image("image_before", png(pushed.before)),
            Image("image_after", png(pushed.after)),
        ]
        return _record(cfg, task, "push", spec, images, moved, meta)
    if task.kind == "poke":
        for attempt in range(POKES_PER_OBJECT):
            try:
                poked = poke(world, spec, rng)
            except PokeDiscarded:
                continue
            meta.update(series_units=["mm", "N"], discarded=attempt)
            images = [Image("image", png(poked.image))]
            return _record(cfg, task, "poke", spec, images, Poke(tuple(poked.series)), meta)
        return None  # every poke was discarded: another object
    if task.kind == "views":
        images = [Image("view", png(im)) for im in table_views(world, spec, rng, cfg.n_views)]
        return _record(cfg, task, "views", spec, images, None, meta)
    raise ValueError(f"unknown task kind {task.kind!r}")


def _record(cfg, task, kind, spec, images, body, meta) -> Record:
    return Record(
        kind=kind,
        robot_id=cfg.robot_id,
        images=images,
        body=body,
        object_id=spec.object_id,
        meta=meta,
        captured_at=_captured_at(cfg, task),
        id=record_id(cfg, task),
    ).validate()


# -- worker processes ------------------------------------------------------------------------------
_world: World | None = None
_cfg: SimConfig | None = None
_maps: Maps | None = None


def _init_worker(cfg: SimConfig, asking: Asking | None = None) -> None:
    global _world, _cfg, _maps
    _world, _cfg = World(cfg.width, cfg.height, cfg.light), cfg
    _maps = asking.connect() if asking is not None else None


def _run(task: Task) -> Record:
    assert _world is not None and _cfg is not None  # _init_worker set them in this process
    return collect(_world, _cfg, task, _maps)


class Collector:
    """Builds records for tasks with `workers` processes (1 = in this process, no pool); a map
    policy (cfg.policy) asks the server `asking` names, from each process."""

    def __init__(self, cfg: SimConfig, workers: int = 1, asking: Asking | None = None):
        if cfg.policy in MAP_POLICIES and asking is None:
            raise ValueError(
                f"policy {cfg.policy}: a server to ask for grasp maps is needed (asking)"
            )
        self.cfg, self.workers, self.asking = cfg, max(1, workers), asking
        self._pool: ProcessPoolExecutor | None = None
        self._world: World | None = None
        self._maps: Maps | None = None

    def __enter__(self) -> Collector:
        if self.workers > 1:
            # spawn, not fork: the parent may already hold gRPC channels and sender threads
            self._pool = ProcessPoolExecutor(
                self.workers,
                mp_context=mp.get_context("spawn"),
                initializer=_init_worker,
                initargs=(self.cfg, self.asking),
            )
        else:
            self._world = World(self.cfg.width, self.cfg.height, self.cfg.light)
            self._maps = self.asking.connect() if self.asking is not None else None
        return self

    def __exit__(self, *exc) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
        if self._world is not None:
            self._world.close()
        if self._maps is not None:
            self._maps.close()

    def run(self, tasks: Iterable[Task]) -> Iterator[Record]:
        """Records in completion order (not task order) when there are several workers."""
        if self._pool is None:
            assert self._world is not None, "run() inside `with Collector(...)`"
            for task in tasks:
                yield collect(self._world, self.cfg, task, self._maps)
            return
        todo = deque(tasks)
        running: set[Future[Record]] = set()
        while todo or running:
            # a few tasks ahead per worker: enough to keep them busy, few enough to stop promptly
            while todo and len(running) < 3 * self.workers:
                running.add(self._pool.submit(_run, todo.popleft()))
            done, running = wait(running, return_when=FIRST_COMPLETED)
            for fut in done:
                yield fut.result()
