"""`curiosity loop`: the curiosity loop on the embedded default, as a loop job (POST /jobs/loop,
curiosity.service.jobs.loops; the worker's side is curiosity.workers.loop) on a service of its own
in the data directory. It starts the job, prints each round as it ends, and at the end a table
and, as its last line, one JSON object: {"rounds": [{"round", "policy", "grasps_collected",
"heldout_success", "heldout_ci", "grasp_auc", "vs_random" (the paired difference and ratio to the
random sampler, curiosity.robot.sim.trials.compare), ...}], "random_success", "random_ci"}.

A stopped loop goes on where it stopped: the data directory's `loop.json` names its job and
setting. Run again there with the same setting, the command watches that job while it is queued
or running (the service's reaper re-queues a job whose worker died: it goes on at its round),
prints it when it has the rounds asked for, and otherwise starts a job that goes on from its rounds
(`continue_from`: more rounds, or after a failure). Another setting there is refused, and so are
rounds after 0 of another policy (round 0 is random whatever the policy, so a copy of a directory
after round 0 can go on with each policy from the same first model)."""

from __future__ import annotations

import json
import os
import secrets
import sys
from pathlib import Path

import httpx
import numpy as np
from pydantic import ValidationError
from rich.console import Console
from rich.table import Table

from curiosity.cli.local import LocalService
from curiosity.cli.polling import ended, job_events, wait_until
from curiosity.robot.sim.trials import ratio_text
from curiosity.service.jobs.loops import LoopJobIn

console = Console(stderr=True, width=None if sys.stderr.isatty() else 200)

STATE_FILE = "loop.json"  # the loop job of this data directory and its setting
# the tests' setting: two rounds of 12 grasps, a short grasp-only training of the 18-bin head (one
# pass a map), 8 held-out objects: about a minute and a half on 2 cores; it says nothing of learning
SMALL = {
    "rounds": 2,
    "grasps_per_round": 12,
    "policy": "greedy",
    "heldout_grasps": 8,
    "train": {
        "stage1_iters": 8,
        "stage2_cycles": 0,
        "batch_size": 8,
        "grasp_angles": "bins",
        "grasp_symmetric": False,
    },
}


class LoopFailed(Exception):
    pass


def setting(body: dict) -> LoopJobIn:
    try:
        return LoopJobIn.model_validate(body)
    except ValidationError as e:
        raise LoopFailed(
            "; ".join(f"{'.'.join(map(str, err['loc']))}: {err['msg']}" for err in e.errors())
        ) from None


def same_setting(state: dict, spec: LoopJobIn, data_dir: Path) -> None:
    """LoopFailed unless the loop recorded in `data_dir` can be gone on from with `spec`."""
    if state.get("key") != spec.resume_key():
        raise LoopFailed(
            f"{data_dir} holds rounds of another setting ({state.get('key')}); use "
            "another --data-dir"
        )
    if state.get("policy") != spec.policy and state.get("rounds_done", 0) > 1:
        raise LoopFailed(
            f"the rounds in {data_dir} after round 0 collected with {state['policy']}, not "
            f"{spec.policy}; use another --data-dir"
        )


class Loop:
    """The command's side: which job to watch or start, and what it prints meanwhile."""

    def __init__(self, data_dir: Path, spec: LoopJobIn, client: httpx.Client):
        self.data_dir, self.spec, self.c = data_dir, spec, client

    @property
    def state_path(self) -> Path:
        return self.data_dir / STATE_FILE

    def job_for(self) -> str:
        """The loop job that answers this run: the recorded one (running, or with the rounds asked
        for) or a new one, going on from the recorded one's rounds."""
        body = self.spec.model_dump(exclude={"continue_from"})
        state = json.loads(self.state_path.read_text()) if self.state_path.exists() else None
        found = self.c.get(f"/jobs/{state['job_id']}") if state else None
        if state is not None and found is not None and found.status_code == 404:
            raise LoopFailed(
                f"{self.state_path} names loop job {state['job_id']}, which this data directory's "
                "database does not hold; use another --data-dir"
            )
        if state is not None:
            assert found is not None  # asked for the recorded job
            job = found.json()
            state["rounds_done"] = len((job.get("result") or {}).get("rounds", [])) or state.get(
                "rounds_done", 0
            )
            same_setting(state, self.spec, self.data_dir)
            if not ended(job) and job["config"]["rounds"] == self.spec.rounds:
                console.print(
                    f"loop job {job['id']} of {self.data_dir} is {job['status']}: watching it",
                    highlight=False,
                )
                return job["id"]
            if (
                job["status"] == "succeeded"
                and job["config"]["rounds"] >= self.spec.rounds
                and (job["config"]["candidates"] or not self.spec.candidates)
            ):
                return job["id"]
            if not ended(job):
                self.c.post(f"/jobs/{job['id']}/cancel")
                wait_until(lambda: self.c.get(f"/jobs/{job['id']}").json(), ended, interval=1.0)
            body["continue_from"] = job["id"]
            console.print(
                f"{state['rounds_done']} round(s) done in {self.data_dir} (loop job {job['id']}, "
                f"{job['status']}): a loop job goes on from there",
                highlight=False,
            )
        r = self.c.post("/jobs/loop", json=body)
        if r.status_code != 202:
            raise LoopFailed(f"POST /jobs/loop: {r.status_code} {r.text}")
        self.save(r.json()["job_id"])
        return r.json()["job_id"]

    def save(self, job_id: str, result: dict | None = None) -> None:
        """loop.json: the job, its setting, and once it has finished its result
        (bench/loop_curve.py reads it)."""
        tmp = self.state_path.with_suffix(".tmp")
        tmp.write_text(
            json.dumps(
                {
                    "job_id": job_id,
                    "key": self.spec.resume_key(),
                    "policy": self.spec.policy,
                    "result": result,
                }
            )
        )
        os.replace(tmp, self.state_path)

    def watch(self, job_id: str) -> dict:
        """Print the job's steps and rounds (its `loop` and `round` events)
        until it ends; its row."""
        for _, type_, data in job_events(self.c, job_id):
            if type_ in ("loop", "round") or (type_ == "status" and data.get("error")):
                console.print(
                    data.get("message") or json.dumps(data), highlight=False, soft_wrap=True
                )
        return wait_until(lambda: self.c.get(f"/jobs/{job_id}").json(), ended, interval=0.5)

    def run(self) -> dict:
        job_id = self.job_for()
        job = self.watch(job_id)
        if job["status"] != "succeeded":
            raise LoopFailed(f"loop job {job_id} {job['status']}: {job['error']}")
        self.save(job_id, job["result"])
        result = dict(job["result"])
        result["rounds"] = result["rounds"][: self.spec.rounds]
        result["job_id"] = job_id
        return result


def _fig(x) -> str:
    return "—" if x is None or (isinstance(x, float) and not np.isfinite(x)) else f"{x:.3f}"


def print_table(result: dict) -> None:
    table = Table(
        title=f"rounds: served model, greedy, {result['heldout_grasps']} grasps of "
        f"{result['heldout_objects']} held-out objects (95% intervals "
        f"resample objects); random sampler {_fig(result['random_success'])} "
        f"[{_fig(result['random_ci'][0])}, {_fig(result['random_ci'][1])}]"
    )
    own = any("candidate_success" in row for row in result["rounds"])
    for col in (
        "round",
        "policy",
        "grasps",
        "val AUC",
        "source AUC",
        "promoted",
        "held-out success",
        "x random [95%]",
        *(["its own model", "x random [95%]"] if own else []),
        "s (collect/train/eval)",
    ):
        table.add_column(col, justify="right")
    for row in result["rounds"]:
        lo, hi = row["heldout_ci"]
        s = row["seconds"]
        mine = (
            [
                f"{_fig(row['candidate_success'])} [{_fig(row['candidate_ci'][0])}, "
                f"{_fig(row['candidate_ci'][1])}]",
                ratio_text(row["candidate_vs_random"]),
            ]
            if "candidate_success" in row
            else ["", ""]
            if own
            else []
        )
        table.add_row(
            str(row["round"]),
            row["policy"],
            str(row["grasps_collected"]),
            _fig(row["grasp_auc"]),
            _fig(row["source_auc"]),
            "yes" if row["promoted"] else "no",
            f"{_fig(row['heldout_success'])} [{_fig(lo)}, {_fig(hi)}]",
            ratio_text(row["vs_random"]),
            *mine,
            f"{s['collect']:.0f}/{s['train_promote']:.0f}/{s['heldout']:.0f}",
        )
    console.print(table)


def run_loop(data_dir: Path, body: dict, *, port: int = 8000, grpc_port: int = 50051) -> int:
    data_dir = Path(data_dir).resolve()
    key = "loop-" + secrets.token_urlsafe(16)
    service = LocalService(
        data_dir, port=port, grpc_port=grpc_port, admin_key=key, log_name="serve.log"
    )
    try:
        spec = setting(body)
        try:
            service.start(timeout=120, ready="/readyz")
        except (RuntimeError, TimeoutError) as e:
            raise LoopFailed(str(e)) from None
        with httpx.Client(
            base_url=service.url, headers={"Authorization": f"Bearer {key}"}, timeout=120
        ) as c:
            result = Loop(data_dir, spec, c).run()
    except LoopFailed as e:
        console.print(f"[red bold]loop failed:[/] {e}")
        return 1
    finally:
        service.stop(grace=30)
    print_table(result)
    print(json.dumps(result))
    return 0
