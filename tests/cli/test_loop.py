"""`curiosity loop`: the bootstrap, the setting a stopped loop goes on with, and the small setting
end to end as loop jobs (two rounds of 12 grasps, a short grasp-only training,
8 held-out objects)."""

import json
import sqlite3
import subprocess
import sys

import numpy as np
import pytest

from curiosity.cli.loop import SMALL, LoopFailed, same_setting, setting
from curiosity.robot.sim.trials import bootstrap_ci, compare
from tests.support import free_port


def test_the_interval_resamples_objects():
    lo, hi = bootstrap_ci(np.array([1.0] * 30 + [0.0] * 70))
    assert lo < 0.3 < hi and 0.1 < hi - lo < 0.25
    assert bootstrap_ci(np.ones(5)) == (1.0, 1.0)


def test_the_map_against_random_is_paired_over_the_same_objects():
    random = np.array([1.0, 0.0] * 50)  # 0.5
    better = np.array([1.0, 1.0] * 50)  # every object random missed, the map took: 1.0
    c = compare(better, random)
    assert c["verdict"] == "beats" and c["ratio"] == 2.0 and c["diff"] == 0.5
    assert (
        0.3 < c["diff_ci"][0] < 0.5 < c["diff_ci"][1] < 0.7
    )  # paired: both rates from the same resampled objects
    assert c["ratio_ci"][0] > 1.5
    same = compare(random[::-1].copy(), random)  # the same rate on other objects
    assert same["verdict"] == "inside the noise" and same["diff_ci"][0] < 0 < same["diff_ci"][1]
    assert compare(random, better)["verdict"] == "loses"
    with pytest.raises(ValueError):
        compare(better[:10], random)


def test_a_stopped_loop_goes_on_only_with_its_own_setting(tmp_path):
    curious = setting(SMALL | {"policy": "curious"})
    after_round_0 = {
        "job_id": "j",
        "key": curious.resume_key(),
        "policy": "greedy",
        "rounds_done": 1,
    }
    same_setting(after_round_0, curious, tmp_path)  # round 0 is random for every policy
    with pytest.raises(LoopFailed, match="another setting"):
        same_setting(after_round_0, setting(SMALL | {"grasps_per_round": 13}), tmp_path)
    with pytest.raises(LoopFailed, match="collected with greedy, not curious"):
        same_setting(after_round_0 | {"rounds_done": 2}, curious, tmp_path)
    with pytest.raises(LoopFailed, match="policy"):
        setting(SMALL | {"policy": "bold"})


def loop(tmp_path, *args: str) -> tuple[dict, str]:
    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "curiosity.cli",
            "loop",
            "--small",
            *args,
            "--data-dir",
            str(tmp_path),
            "--port",
            str(free_port()),
            "--grpc-port",
            str(free_port()),
        ],
        capture_output=True,
        text=True,
        timeout=230,
    )
    assert out.returncode == 0, out.stderr[-4000:]
    return json.loads(out.stdout.strip().splitlines()[-1]), out.stderr


@pytest.mark.timeout(400)  # the small setting: ~90 s on 2 shared cores, in three runs
def test_the_small_setting_runs_end_to_end_and_goes_on_where_it_stopped(tmp_path):
    first_run, _ = loop(tmp_path, "--rounds", "1")
    result, stderr = loop(tmp_path)  # one more round: a loop job that goes on from the first one's
    assert "1 round(s) done" in stderr
    first, second = result["rounds"]
    assert first == first_run["rounds"][0]  # not collected or trained again
    assert (first["policy"], second["policy"]) == ("random", "greedy")
    assert first["grasps_collected"] == second["grasps_collected"] == 12
    assert first["promoted"] and first["init_from_model"] is None
    assert second["init_from_model"] == first["model_id"]  # fine-tuned from the served model
    for row in result["rounds"]:
        lo, hi = row["heldout_ci"]
        assert 0.0 <= lo <= row["heldout_success"] <= hi <= 1.0
        assert row["vs_random"]["random_success"] == result["random_success"]
    assert (
        0.0 <= result["random_ci"][0] <= result["random_success"] <= result["random_ci"][1] <= 1.0
    )
    assert "held-out objects" in stderr and ("PROMOTED" in stderr or "not promoted" in stderr)

    db = sqlite3.connect(tmp_path / "curiosity.db")
    # round 1's grasps were chosen by round 0's model, asked for its grasp map, and say so
    rows = db.execute(
        "SELECT json_extract(meta, '$.model_id'), json_extract(meta, '$.p') FROM interactions "
        "WHERE json_extract(meta, '$.policy') = 'greedy'"
    ).fetchall()
    assert (
        len(rows) == 12
        and {m for m, _ in rows} == {first["model_id"]}
        and all(0 <= p <= 1 for _, p in rows)
    )
    source = db.execute(
        "SELECT json_extract(metrics, '$.provenance.init_from_model.model_id') FROM models "
        "WHERE id = ?",
        (second["model_id"],),
    ).fetchone()[0]
    assert source == first["model_id"]  # and the provenance names it
    loops = db.execute(
        "SELECT id, json_extract(config, '$.continue_from') FROM jobs WHERE kind = 'loop' "
        "ORDER BY created_at"
    ).fetchall()
    assert [c for _, c in loops] == [None, first_run["job_id"]] and loops[1][0] == result["job_id"]
    trained = db.execute(
        "SELECT id, json_extract(config, '$.loop_id') FROM jobs WHERE kind = 'train' "
        "ORDER BY created_at"
    ).fetchall()
    assert trained == [
        (first["train_job_id"], first_run["job_id"]),
        (second["train_job_id"], result["job_id"]),
    ]

    # with --candidates each round's own model is measured too (a promoted one already was): no
    # round is collected or trained again, and the served model is the same after
    again, _ = loop(tmp_path, "--candidates")
    rounds = again["rounds"]
    mine = ("candidate_success", "candidate_ci", "candidate_vs_random", "candidate_per_object")
    assert [{k: v for k, v in row.items() if k not in mine} for row in rounds] == result["rounds"]
    for row in rounds:
        lo, hi = row["candidate_ci"]
        assert 0.0 <= lo <= row["candidate_success"] <= hi <= 1.0
        assert (
            len(row["candidate_per_object"])
            == len(row["heldout_per_object"])
            == result["heldout_objects"]
        )
        if row["promoted"]:
            assert row["candidate_success"] == row["heldout_success"]
    assert db.execute("SELECT count(*) FROM jobs WHERE kind = 'train'").fetchone()[0] == 2
    served = db.execute(
        "SELECT id FROM models WHERE promoted_at IS NOT NULL ORDER BY promoted_at DESC LIMIT 1"
    ).fetchone()[0]
    assert served == rounds[-1]["served"]
