"""`curiosity loop`: rounds of collecting with the served model's grasp policy, fine-tuning on
everything collected so far, and promoting only without regression, on the embedded default.

Round 0: the simulated robot collects `grasps_per_round` grasps with the random sampler, a
training job trains the grasp task from the init, and its model is promoted (nothing is served
yet). Round r > 0: the robot collects as many grasps with `policy` (greedy or curious) through
the running server's /graspmap, with the model served now; a training job fine-tunes from that
model (`init_from_model`) on every grasp stored so far; the new model is promoted only if its
validation grasp AUC did not fall below its source's, both measured by the new job on the same
validation grasps (`promotion`). After each round the served model grasps held-out objects (the
sim's eval split, never trained on) greedily, without exploration: `heldout_success`, with a 95%
interval by bootstrap over objects; the random sampler grasps the same episodes once
(`random_success`). Everything goes through the public API, as in `curiosity demo`.

A stopped loop goes on where it stopped: each finished round is written to the data directory's
`loop.json` (with the random sampler's held-out figures), and a later run with the same setting
there starts from the next round (`--rounds` may grow). Rounds after 0 of another policy are
refused; round 0 is random whatever the policy, so a copy of a directory after round 0 can go on
with each policy from the same first model.

With `candidates`, each round's own model is measured on the held-out objects too, promoted or
not (`candidate_success`, `candidate_ci`, `candidate_vs_random`): the learning curve of training
on more grasps, apart from the promotion rule; the served model is restored after. Every
measurement keeps its per-object successes (`heldout_per_object`, `candidate_per_object`, in the
held-out objects' order), so two loops' rounds compare object by object (the episodes are the same).

Prints a table per round (the decision and its figures) and, as its last line, one JSON object:
{"rounds": [{"round", "policy", "grasps_collected", "heldout_success", "heldout_ci", "grasp_auc",
"vs_random" (the paired difference and ratio to the random sampler, cli/grasping.compare), ...}],
"random_success", "random_ci"}.
"""

from __future__ import annotations

import json
import os
import secrets
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import httpx
import numpy as np
from rich.console import Console
from rich.table import Table

from curiosity.cli.grasping import bootstrap_ci, compare, heldout_success
from curiosity.cli.local import LocalService
from curiosity.cli.polling import wait_job, wait_until

console = Console(stderr=True, width=None if sys.stderr.isatty() else 200)


STATE_FILE = "loop.json"  # the rounds done, in the data directory: a stopped loop goes on from there


class LoopFailed(Exception):
    pass


@dataclass
class LoopConfig:
    """The full setting (README, "Rounds"); `small()` is the tests' few-minute one."""

    rounds: int = 4
    grasps_per_round: int = 300
    policy: str = "curious"  # rounds after the first: greedy or curious (random: a control)
    explore: float | None = None  # the map policy's exploration share (None: its default)
    heldout_grasps: int = 300  # grasp episodes on the 250 held-out objects, round robin (cli/grasping.py)
    preset: str = "cpu"
    train: dict = field(default_factory=lambda: {"stage1_iters": 250, "stage2_cycles": 0})  # TrainJobIn fields
    seed: int = 0
    workers: int = 1  # simulation processes
    candidates: bool = False  # also each round's own model on the held-out objects, promoted or not

    def resume_key(self) -> dict:
        """What rounds done in a data directory must share with this config to be gone on from
        (the policy is checked per round: round 0 is random whatever the policy)."""
        return {"grasps_per_round": self.grasps_per_round, "heldout_grasps": self.heldout_grasps, "preset": self.preset,
                "train": self.train, "seed": self.seed, "explore": self.explore}

    @classmethod
    def small(cls, **changes) -> LoopConfig:
        """Two rounds of 12 grasps, a short grasp-only training of the 18-bin head (one pass a map),
        8 held-out objects: about a minute on 2 cores; it says nothing about learning."""
        base = cls(rounds=2, grasps_per_round=12, policy="greedy", heldout_grasps=8,
                   train={"stage1_iters": 8, "stage2_cycles": 0, "batch_size": 8, "grasp_angles": "bins",
                          "grasp_symmetric": False})
        for name, value in changes.items():
            setattr(base, name, value)
        return base


def promotion(round_: int, auc: float | None, source_auc: float | None) -> tuple[bool, str]:
    """Whether a round's model is promoted, and why in words. Round 0's is (nothing is served);
    later ones only when their validation grasp AUC is at least their source's on the same grasps.
    An AUC that cannot be measured (validation grasps of one outcome) keeps the served model: no
    regression is not shown."""
    if round_ == 0:
        return True, "the first model (nothing served yet)"
    if auc is None or source_auc is None:
        return False, "validation AUC undefined (too few validation grasps, or all of one outcome): kept the served model"
    if auc >= source_auc:
        return True, f"validation AUC {auc:.3f} >= {source_auc:.3f} (its source's, same grasps)"
    return False, f"validation AUC fell: {auc:.3f} < {source_auc:.3f} (its source's, same grasps): kept the served model"


@dataclass
class Loop:
    data_dir: Path
    cfg: LoopConfig
    port: int = 8000
    grpc_port: int = 50051
    key: str = field(default_factory=lambda: "loop-" + secrets.token_urlsafe(16))
    service: LocalService | None = None
    served: str | None = None

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def client(self) -> httpx.Client:
        return httpx.Client(base_url=self.url, headers={"Authorization": f"Bearer {self.key}"}, timeout=120)

    def start(self) -> None:
        self.service = LocalService(self.data_dir, port=self.port, grpc_port=self.grpc_port, admin_key=self.key,
                                    log_name="serve.log")
        try:
            self.service.start(timeout=120, ready="/readyz")
        except (RuntimeError, TimeoutError) as e:
            raise LoopFailed(str(e)) from None

    def stop(self) -> None:
        if self.service is not None:
            self.service.stop(grace=30)

    def collect(self, round_: int, policy: str) -> int:
        from curiosity.robot.cli import run_robot

        summary = run_robot(self.url, self.key, grasps=self.cfg.grasps_per_round, seed=self.cfg.seed * 1000 + round_,
                            robot_id=f"loop-{self.cfg.seed}", workers=self.cfg.workers, policy=policy,
                            explore=self.cfg.explore, spool_dir=self.data_dir / "robot-spool", console=console,
                            progress=False, check=False)
        if not summary.ok:
            raise LoopFailed(f"round {round_}: the robot did not deliver everything: {summary.error or summary.undelivered}")
        return summary.delivered["grasp"]

    def train(self, c: httpx.Client, round_: int) -> dict:
        body = {"preset": self.cfg.preset, "tasks": ["grasp"], "seed": self.cfg.seed, "name": f"loop round {round_}",
                "evaluate": True, **self.cfg.train}
        if self.served is not None:
            body["init_from_model"] = self.served
        r = c.post("/jobs/train", json=body)
        if r.status_code != 202:
            raise LoopFailed(f"round {round_}: POST /jobs/train: {r.status_code} {r.text}")
        job = wait_job(c, r.json()["job_id"], interval=1.0)
        if job["status"] != "succeeded":
            raise LoopFailed(f"round {round_}: training job {job['id']} {job['status']}: {job['error']}")
        return c.get(f"/models/{job['model_id']}").json()

    def promote(self, c: httpx.Client, model_id: str) -> None:
        r = c.post(f"/models/{model_id}/promote")
        if r.status_code != 200:
            raise LoopFailed(f"promote {model_id}: {r.status_code} {r.text}")
        if r.json()["index_job_id"]:
            job = wait_job(c, r.json()["index_job_id"], interval=0.5)
            if job["status"] != "succeeded":
                raise LoopFailed(f"index job of {model_id} {job['status']}: {job['error']}")
        wait_until(lambda: c.get("/readyz").json()["checks"], lambda ch: ch.get("model") == f"serving model {model_id}",
                   timeout=120, interval=0.3)
        self.served = model_id

    @property
    def state_path(self) -> Path:
        return self.data_dir / STATE_FILE

    def load_state(self) -> dict:
        """The rounds already done in this data directory (STATE_FILE), checked against this
        config: a loop goes on where it stopped, and refuses to mix rounds of another setting."""
        key = self.cfg.resume_key()
        if not self.state_path.exists():
            return {"key": key, "rounds": [], "random": None}
        state = json.loads(self.state_path.read_text())
        if state.get("key") != key:
            raise LoopFailed(f"{self.data_dir} holds rounds of another setting ({state.get('key')}); "
                             "use another --data-dir")
        for row in state["rounds"]:
            if row["round"] > 0 and row["policy"] != self.cfg.policy:
                raise LoopFailed(f"round {row['round']} in {self.data_dir} collected with {row['policy']}, not "
                                 f"{self.cfg.policy}; use another --data-dir")
        return state

    def save_state(self, state: dict) -> None:
        tmp = self.state_path.with_suffix(".tmp")
        tmp.write_text(json.dumps(state))
        os.replace(tmp, self.state_path)

    def run(self) -> dict:
        cfg = self.cfg
        t0 = time.perf_counter()
        state = self.load_state()
        rows = state["rounds"]
        if state["random"] is None:
            state["random"] = heldout_success("random", cfg.heldout_grasps, cfg.workers).tolist()
            self.save_state(state)
        random = np.array(state["random"])
        console.print(f"random sampler on {len(random)} held-out objects ({cfg.heldout_grasps} grasps): "
                      f"{random.mean():.3f} ({time.perf_counter() - t0:.1f} s)", highlight=False)
        if rows:
            self.served = rows[-1]["served"]
            console.print(f"{len(rows)} round(s) done in {self.data_dir}: going on from round {len(rows)} "
                          f"(served model {self.served})", highlight=False)
        with self.client() as c:
            for r in range(len(rows), cfg.rounds):
                t = time.perf_counter()
                policy = "random" if r == 0 else cfg.policy
                n = self.collect(r, policy)
                collected = time.perf_counter() - t
                model = self.train(c, r)
                metrics = model["metrics"]
                auc = (metrics.get("validation_heads") or {}).get("grasp_auc")
                source_auc = ((metrics.get("init_from_model") or {}).get("validation_heads") or {}).get("grasp_auc")
                promoted, why = promotion(r, auc, source_auc)
                if promoted:
                    self.promote(c, model["id"])
                trained = time.perf_counter() - t - collected
                success = heldout_success("greedy", cfg.heldout_grasps, cfg.workers, self.url, self.key)
                lo, hi = bootstrap_ci(success)
                rows.append({"round": r, "policy": policy, "grasps_collected": n,
                             "grasps_total": n + (rows[-1]["grasps_total"] if rows else 0),
                             "heldout_success": float(success.mean()), "heldout_per_object": success.tolist(),
                             "heldout_ci": [lo, hi], "vs_random": compare(success, random), "grasp_auc": auc,
                             "source_auc": source_auc, "model_id": model["id"],
                             "init_from_model": (metrics.get("init_from_model") or {}).get("model_id"),
                             "promoted": promoted, "served": self.served, "decision": why,
                             "seconds": {"collect": round(collected, 1), "train_promote": round(trained, 1),
                                         "heldout": round(time.perf_counter() - t - collected - trained, 1)}})
                self.save_state(state)
                verdict = "PROMOTED" if promoted else "not promoted"
                console.print(f"round {r} ({policy}, {n} grasps): model {model['id']} {verdict}: {why}; "
                              f"served model greedy on held-out objects {success.mean():.3f} [{lo:.3f}, {hi:.3f}], "
                              f"{ratio_text(rows[-1]['vs_random'])} random", highlight=False, soft_wrap=True)
            if cfg.candidates:
                self.candidates(c, state)
        lo, hi = bootstrap_ci(random)
        return {"rounds": rows[:cfg.rounds], "random_success": float(random.mean()), "random_ci": [lo, hi],
                "heldout_grasps": cfg.heldout_grasps, "heldout_objects": len(random),
                "seconds": round(time.perf_counter() - t0, 1)}


    def candidates(self, c: httpx.Client, state: dict) -> None:
        """Each round's own model greedy on the held-out objects, promoted or not: the learning
        curve of training on more grasps, apart from the promotion rule. A round that was promoted
        was measured so already; one that was not is served for the measurement, and the served
        model is restored after."""
        rows, random = state["rounds"][:self.cfg.rounds], np.array(state["random"])
        try:
            for row in rows:
                if "candidate_per_object" in row:
                    continue
                if row["promoted"] and "heldout_per_object" in row:
                    success = np.array(row["heldout_per_object"])
                else:  # not served when the round was measured (or measured before the arrays were kept)
                    self.promote(c, row["model_id"])
                    success = heldout_success("greedy", self.cfg.heldout_grasps, self.cfg.workers, self.url, self.key)
                    console.print(f"round {row['round']}'s own model greedy on held-out objects {success.mean():.3f}, "
                                  f"{ratio_text(compare(success, random))} random", highlight=False)
                row.update(candidate_success=float(success.mean()), candidate_ci=list(bootstrap_ci(success)),
                           candidate_vs_random=compare(success, random), candidate_per_object=success.tolist())
                self.save_state(state)
        finally:
            if rows and self.served != rows[-1]["served"]:
                self.promote(c, rows[-1]["served"])


def _fig(x) -> str:
    return "—" if x is None or (isinstance(x, float) and not np.isfinite(x)) else f"{x:.3f}"


def ratio_text(c: dict) -> str:
    lo, hi = c["ratio_ci"]
    return f"{c['ratio']:.2f} [{lo:.2f}, {hi:.2f}] {c['verdict']}"


def print_table(result: dict) -> None:
    table = Table(title=f"rounds: served model, greedy, {result['heldout_grasps']} grasps of {result['heldout_objects']} "
                        "held-out objects (95% intervals "
                        f"resample objects); random sampler {_fig(result['random_success'])} "
                        f"[{_fig(result['random_ci'][0])}, {_fig(result['random_ci'][1])}]")
    own = any("candidate_success" in row for row in result["rounds"])
    for col in ("round", "policy", "grasps", "val AUC", "source AUC", "promoted", "held-out success", "x random [95%]",
                *(["its own model", "x random [95%]"] if own else []), "s (collect/train/eval)"):
        table.add_column(col, justify="right")
    for row in result["rounds"]:
        lo, hi = row["heldout_ci"]
        s = row["seconds"]
        mine = [f"{_fig(row['candidate_success'])} [{_fig(row['candidate_ci'][0])}, {_fig(row['candidate_ci'][1])}]",
                ratio_text(row["candidate_vs_random"])] if "candidate_success" in row else ["", ""] if own else []
        table.add_row(str(row["round"]), row["policy"], str(row["grasps_collected"]), _fig(row["grasp_auc"]),
                      _fig(row["source_auc"]), "yes" if row["promoted"] else "no",
                      f"{_fig(row['heldout_success'])} [{_fig(lo)}, {_fig(hi)}]", ratio_text(row["vs_random"]), *mine,
                      f"{s['collect']:.0f}/{s['train_promote']:.0f}/{s['heldout']:.0f}")
    console.print(table)


def run_loop(data_dir: Path, cfg: LoopConfig, *, port: int = 8000, grpc_port: int = 50051) -> int:
    from curiosity.robot.policy import POLICIES

    if cfg.policy not in POLICIES:
        raise LoopFailed(f"policy: {cfg.policy!r} is not one of {', '.join(POLICIES)}")
    loop = Loop(Path(data_dir).resolve(), cfg, port=port, grpc_port=grpc_port)
    try:
        loop.start()
        result = loop.run()
    except LoopFailed as e:
        console.print(f"[red bold]loop failed:[/] {e}")
        return 1
    finally:
        loop.stop()
    print_table(result)
    print(json.dumps(result))
    return 0
