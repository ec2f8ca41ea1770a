"""A loop job (curiosity.service.jobs.loops): rounds of grasping with the served model's policy,
fine-tuning on every grasp so far, and serving the new model only without regression, all in this
worker process.

Per round: the simulated robot (curiosity.robot.sim) collects `grasps_per_round` grasps, round 0
with the random sampler and later rounds with the policy, asking the loop's served model for its
grasp map through the engine the API serves with (`EngineMaps`: the same answer as `/graspmap`,
so the choice is the one a robot makes over the wire); the records are stored through ingest, as
any robot's. A training job of the round (a job row of its own, `loop_id` in its config) is run
in this process, fine-tuning from the served model (`init_from_model`); its model is promoted
when `promotion` says so (and its retrieval index built, here too). Then the served model grasps
the held-out objects greedily, and the row of the round goes into the job's events and its state.

Child jobs run here, not through the queue: a loop waiting for a queued job would hold the only
worker of the embedded default forever. A child that another worker took (after this worker
died, the reaper re-sent it) is waited for instead.

The state (the random sampler's held-out figures, the rounds done, the round's training job) is
the job's checkpoint: a worker killed mid-round goes on at that round, re-collecting its grasps
(the same records: duplicates) and resuming its training job from that job's own checkpoint."""

from __future__ import annotations

import json
import threading
import time

import numpy as np

from curiosity.robot.records import Record
from curiosity.robot.sim.collector import Collector, SimConfig, Task
from curiosity.robot.sim.trials import bootstrap_ci, compare, heldout_success, ratio_text
from curiosity.service.config import get_settings
from curiosity.service.errors import Conflict
from curiosity.service.interactions.images import decode
from curiosity.service.interactions.ingest import CREATED, DUPLICATE, ImagePart, Submission, ingest
from curiosity.service.jobs import lifecycle as jobs
from curiosity.service.jobs.loops import LoopJobIn, promotion
from curiosity.service.models import registry
from curiosity.service.serving.onnx_engine import Engine, answered
from curiosity.workers import runner
from curiosity.workers.lease import LeaseLost
from curiosity.workers.train import TrainingCancelled

CHUNK = 32  # records stored per ingest transaction
# a round's share of its progress: collecting, training (and serving), measuring
SHARES = (0.25, 0.55, 0.20)


class EngineMaps:
    """A map policy's grasp maps from a loaded model (curiosity.robot.sim.collector.Asking's
    interface), answered as `/graspmap` answers them (onnx_engine.answered)."""

    def __init__(self, engine: Engine):
        self.engine = engine

    def connect(self):
        def ask(image: bytes) -> dict:
            return answered(self.engine.graspmap(decode(image)))

        ask.close = lambda: None  # type: ignore[attr-defined]
        return ask


class Loop:
    def __init__(self, run: runner.JobRun):
        self.run = run
        self.spec = LoopJobIn.model_validate(run.config)
        with run.db.read() as session:
            self.owner = jobs.get_job(session, run.job_id).owner
        self.engines: dict[str, Engine] = {}
        self.state = self.load_state()

    # --- state ------------------------------------------------------------------------------------

    def load_state(self) -> dict:
        """The job's own checkpoint (a resumed job), else the rounds of
        `continue_from`, else none."""
        run = self.run
        key = run.checkpoint
        if key is None and self.spec.continue_from:
            with run.db.read() as session:
                source = jobs.get_job(session, self.spec.continue_from)
                key = source.checkpoint
            if key is None:
                raise RuntimeError(
                    f"continue_from: loop job {self.spec.continue_from} finished no round "
                    "to go on from"
                )
        if key is None:
            return {"random": None, "rounds": [], "child": None}
        state = json.loads(run.blobs.get(key))
        state["child"] = (
            state["child"] if run.checkpoint else None
        )  # another job's training is not this one's
        for row in state["rounds"]:
            if row["round"] > 0 and row["policy"] != self.spec.policy:
                raise RuntimeError(
                    f"continue_from: round {row['round']} collected with {row['policy']}, not "
                    f"{self.spec.policy}"
                )
        return state

    def save(self) -> None:
        self.run.lease.update(checkpoint=self.run.put(json.dumps(self.state).encode()))
        self.run.lease.beat()

    def phase(self, r: int, part: int, words: str, done: float = 0.0) -> None:
        """Where the loop is: an event (the job's phase, the log) and the job's progress."""
        self.check()
        rounds = self.spec.rounds
        self.run.lease.update(progress=(r + sum(SHARES[:part]) + SHARES[part] * done) / rounds)
        if done == 0.0:
            self.run.event(
                "loop",
                {
                    "round": r,
                    "rounds": rounds,
                    "phase": f"round {r} (rounds 0 to {rounds - 1}): {words}",
                    "message": f"round {r}: {words}",
                },
            )

    def check(self) -> None:
        if self.run.lease.lost:
            raise LeaseLost()
        if self.run.lease.canceled:
            raise TrainingCancelled(0, 0)

    # --- the parts of a round ---------------------------------------------------------------------

    def engine(self, model_id: str) -> Engine:
        if model_id not in self.engines:
            with self.run.db.read() as session:
                artifacts = dict(registry.get_model(session, model_id).artifacts)
            self.engines[model_id] = Engine.of_model(
                model_id, artifacts, self.run.blobs, get_settings().onnx_threads
            )
        return self.engines[model_id]

    def collect(self, r: int, policy: str, served: str | None) -> int:
        """The round's grasps, stored; how many (new or already stored by an earlier attempt)."""
        spec = self.spec
        cfg = SimConfig(
            seed=spec.seed * 1000 + r,
            robot_id=f"loop-{spec.seed}",
            policy=policy,
            explore=spec.explore,
        )
        asking = EngineMaps(self.engine(served)) if policy != "random" else None
        stored, batch = 0, []
        with Collector(cfg, 1, asking) as collector:
            for i, record in enumerate(
                collector.run([Task("grasp", i) for i in range(spec.grasps_per_round)])
            ):
                batch.append(record)
                if len(batch) == CHUNK or i == spec.grasps_per_round - 1:
                    stored += self.store(batch)
                    batch = []
                    self.phase(r, 0, "", done=(i + 1) / spec.grasps_per_round)
        return stored

    def store(self, records: list[Record]) -> int:
        subs = [
            Submission(
                record=None,
                record_json=rec.json_bytes(),
                claimed_id=rec.id,
                images=[ImagePart(im.role, im.data) for im in rec.images],
            )
            for rec in records
        ]
        outcomes = ingest(self.run.db, self.run.blobs, subs)
        bad = [o for o in outcomes if o.status not in (CREATED, DUPLICATE)]
        if bad:
            raise RuntimeError(
                f"the simulated robot's record {bad[0].id} was refused: {bad[0].status}: "
                f"{bad[0].error.detail if bad[0].error else ''}"
            )
        return len(outcomes)

    def child(self, kind: str, config: dict, session=None) -> str:
        """A job of the loop's (not sent to the broker: run_child runs it), committed with whatever
        `session` holds."""
        if session is None:
            with self.run.db.session() as session:
                return self.child(kind, config, session)
        return jobs.create_job(
            session, kind=kind, config={**config, "loop_id": self.run.job_id}, owner=self.owner
        ).id

    def run_child(self, job_id: str) -> dict:
        """Run the job here (or wait for the worker that holds it); its row once it ended. A cancel
        of the loop cancels it."""
        stop = threading.Event()

        def pass_on_cancel():
            while not stop.wait(0.5):
                if self.run.lease.canceled or self.run.lease.lost:
                    with self.run.db.session() as session:
                        try:
                            jobs.cancel(session, job_id)
                        except Conflict:  # it has ended meanwhile
                            pass
                    return

        watcher = threading.Thread(
            target=pass_on_cancel, name=f"loop-cancel-{job_id[:8]}", daemon=True
        )
        watcher.start()
        try:
            runner.run_job(job_id)  # "skipped" when another worker holds it: wait for that one
            while True:
                with self.run.db.read() as session:
                    job = jobs.to_dict(jobs.get_job(session, job_id))
                if job["status"] in jobs.TERMINAL:
                    break
                time.sleep(1.0)
        finally:
            stop.set()
            watcher.join()
        self.check()
        return job

    def train(self, r: int, served: str | None) -> dict:
        """The round's training job (created once: a resumed loop resumes it),
        run; its model's row."""
        spec, child = self.spec, self.state.get("child")
        if child is None or child["round"] != r:
            body = {
                **spec.train,
                "preset": spec.preset,
                "tasks": ["grasp"],
                "seed": spec.seed,
                "evaluate": True,
                "name": f"{spec.name or 'loop'} round {r}",
            }
            if served is not None:
                body["init_from_model"] = served
            with self.run.db.read() as session:
                config = jobs.parse_train_config(session, body)
            child = self.state["child"] = {"round": r, "job_id": self.child("train", config)}
            self.save()
        job = self.run_child(child["job_id"])
        if job["status"] != jobs.SUCCEEDED:
            raise RuntimeError(
                f"round {r}: training job {job['id']} {job['status']}: {job['error']}"
            )
        with self.run.db.read() as session:
            return registry.to_dict(registry.get_model(session, job["model_id"]), None, full=True)

    def serve(self, model_id: str) -> None:
        """Promote the model, as POST /models/{id}/promote does, its retrieval index built here."""
        with self.run.db.session() as session:
            model = registry.promote(session, model_id, commit=False)
            if model.gallery:
                session.commit()
                return
            index = self.child(
                "index", {"model_id": model_id}, session
            )  # the promotion commits with it
        job = self.run_child(index)
        if job["status"] != jobs.SUCCEEDED:
            raise RuntimeError(
                f"the retrieval index of model {model_id} {job['status']}: {job['error']}"
            )

    def heldout(self, model_id: str) -> np.ndarray:
        return heldout_success(
            "greedy", self.spec.heldout_grasps, 1, asking=EngineMaps(self.engine(model_id))
        )

    # --- the loop ---------------------------------------------------------------------------------

    def go(self) -> dict:
        spec, state, t0 = self.spec, self.state, time.perf_counter()
        if state["random"] is None:
            self.phase(
                0, 0, f"the random sampler on the held-out objects ({spec.heldout_grasps} grasps)"
            )
            state["random"] = heldout_success("random", spec.heldout_grasps, 1).tolist()
            self.save()
        random = np.array(state["random"])
        rows = state["rounds"]
        for r in range(len(rows), spec.rounds):
            t = time.perf_counter()
            policy = "random" if r == 0 else spec.policy
            served = rows[-1]["served"] if rows else None
            self.phase(r, 0, f"collecting {spec.grasps_per_round} grasps ({policy})")
            n = self.collect(r, policy, served)
            collected = time.perf_counter() - t
            self.phase(r, 1, "training" + (f" from model {served}" if served else ""))
            model = self.train(r, served)
            metrics = model["metrics"] or {}
            auc = (metrics.get("validation_heads") or {}).get("grasp_auc")
            source_auc = ((metrics.get("init_from_model") or {}).get("validation_heads") or {}).get(
                "grasp_auc"
            )
            promoted, why = promotion(r, auc, source_auc)
            if promoted:
                self.serve(model["id"])
                served = model["id"]
            trained = time.perf_counter() - t - collected
            self.phase(
                r, 2, f"the served model on the held-out objects ({spec.heldout_grasps} grasps)"
            )
            success = self.heldout(served)
            row = {
                "round": r,
                "policy": policy,
                "grasps_collected": n,
                "grasps_total": n + (rows[-1]["grasps_total"] if rows else 0),
                "heldout_success": float(success.mean()),
                "heldout_ci": list(bootstrap_ci(success)),
                "heldout_per_object": success.tolist(),
                "vs_random": compare(success, random),
                "grasp_auc": auc,
                "source_auc": source_auc,
                "model_id": model["id"],
                "train_job_id": self.state["child"]["job_id"],
                "init_from_model": (metrics.get("init_from_model") or {}).get("model_id"),
                "promoted": promoted,
                "served": served,
                "decision": why,
            }
            row["seconds"] = {
                "collect": round(collected, 1),
                "train_promote": round(trained, 1),
                "heldout": round(time.perf_counter() - t - collected - trained, 1),
            }
            rows.append(
                runner.jsonable(row)
            )  # an undefined ratio (random's rate 0) is null, as JSON has it
            state["child"] = None
            self.save()
            self.run.event(
                "round",
                {
                    **{k: v for k, v in rows[-1].items() if not k.endswith("per_object")},
                    "message": round_line(row),
                },
            )
        if spec.candidates:
            self.candidates(random)
        self.run.lease.update(progress=1.0)
        out = result(state, spec)
        out["seconds"] = round(time.perf_counter() - t0, 1)
        return out

    def candidates(self, random: np.ndarray) -> None:
        """Each round's own model greedy on the held-out objects, promoted or not (rounds measured
        so already are left): the learning curve of training on more grasps, apart
        from the promotion rule."""
        for row in self.state["rounds"][: self.spec.rounds]:
            if "candidate_per_object" in row:
                continue
            self.phase(row["round"], 2, f"round {row['round']}'s own model on the held-out objects")
            own = (
                np.array(row["heldout_per_object"])
                if row["promoted"]
                else self.heldout(row["model_id"])
            )
            row.update(
                runner.jsonable(
                    {
                        "candidate_success": float(own.mean()),
                        "candidate_ci": list(bootstrap_ci(own)),
                        "candidate_vs_random": compare(own, random),
                        "candidate_per_object": own.tolist(),
                    }
                )
            )
            self.save()
            self.run.event(
                "log",
                {
                    "message": f"round {row['round']}'s own model greedy on held-out objects "
                    f"{own.mean():.3f}, {ratio_text(row['candidate_vs_random'])} against random"
                },
            )


def result(state: dict, spec: LoopJobIn) -> dict:
    """The job's result: every round's row, and the random sampler on the same held-out episodes."""
    random = np.array(state["random"])
    return runner.jsonable(
        {
            "rounds": state["rounds"][: spec.rounds],
            "random_success": float(random.mean()),
            "random_ci": list(bootstrap_ci(random)),
            "random_per_object": state["random"],
            "heldout_grasps": spec.heldout_grasps,
            "heldout_objects": len(random),
        }
    )


def round_line(row: dict) -> str:
    """A finished round in words, as the loop's log says it."""
    lo, hi = row["heldout_ci"]
    verdict = "PROMOTED" if row["promoted"] else "not promoted"
    return (
        f"round {row['round']} ({row['policy']}, {row['grasps_collected']} grasps): model "
        f"{row['model_id']} {verdict}: {row['decision']}; served model greedy on held-out objects "
        f"{row['heldout_success']:.3f} [{lo:.3f}, {hi:.3f}], "
        f"{ratio_text(row['vs_random'])} against random"
    )


def run_loop(run: runner.JobRun) -> None:
    run.result = Loop(run).go()
