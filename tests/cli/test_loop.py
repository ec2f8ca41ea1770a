"""`curiosity loop`: the promotion rule, the bootstrap, and the small setting end to end (about 90 s
on 2 shared cores: two rounds of 12 grasps, a short grasp-only training, 8 held-out objects)."""

import json
import sqlite3
import subprocess
import sys

import numpy as np
import pytest

from curiosity.cli.grasping import bootstrap_ci, compare
from curiosity.cli.loop import STATE_FILE, Loop, LoopConfig, LoopFailed, promotion
from tests.support import free_port


def test_a_round_whose_auc_fell_is_not_promoted():
    assert promotion(0, None, None)[0]  # the first model: nothing is served yet
    assert promotion(2, 0.71, 0.70)[0] and promotion(2, 0.70, 0.70)[0]  # did not fall
    promoted, why = promotion(2, 0.69, 0.70)
    assert not promoted and "fell" in why and "0.690 < 0.700" in why
    assert not promotion(1, None, 0.7)[0] and not promotion(1, 0.7, None)[0]  # not measured: not shown not to fall


def test_the_interval_resamples_objects():
    lo, hi = bootstrap_ci(np.array([1.0] * 30 + [0.0] * 70))
    assert lo < 0.3 < hi and 0.1 < hi - lo < 0.25
    assert bootstrap_ci(np.ones(5)) == (1.0, 1.0)


def test_the_map_against_random_is_paired_over_the_same_objects():
    random = np.array([1.0, 0.0] * 50)  # 0.5
    better = np.array([1.0, 1.0] * 50)  # every object random missed, the map took: 1.0
    c = compare(better, random)
    assert c["verdict"] == "beats" and c["ratio"] == 2.0 and c["diff"] == 0.5
    assert 0.3 < c["diff_ci"][0] < 0.5 < c["diff_ci"][1] < 0.7  # paired: both rates from the same resampled objects
    assert c["ratio_ci"][0] > 1.5
    same = compare(random[::-1].copy(), random)  # the same rate on other objects
    assert same["verdict"] == "inside the noise" and same["diff_ci"][0] < 0 < same["diff_ci"][1]
    assert compare(random, better)["verdict"] == "loses"
    with pytest.raises(ValueError):
        compare(better[:10], random)


def test_a_stopped_loop_goes_on_only_with_its_own_setting(tmp_path):
    cfg = LoopConfig.small(policy="curious")
    done = {"round": 0, "policy": "random", "served": "m0"}
    (tmp_path / STATE_FILE).write_text(json.dumps({"key": cfg.resume_key(), "rounds": [done], "random": [0.5]}))
    assert Loop(tmp_path, cfg).load_state()["rounds"] == [done]  # round 0 is random for every policy
    with pytest.raises(LoopFailed, match="another setting"):
        Loop(tmp_path, LoopConfig.small(grasps_per_round=13)).load_state()
    later = {"round": 1, "policy": "greedy", "served": "m1"}
    (tmp_path / STATE_FILE).write_text(json.dumps({"key": cfg.resume_key(), "rounds": [done, later], "random": [0.5]}))
    with pytest.raises(LoopFailed, match="collected with greedy, not curious"):
        Loop(tmp_path, cfg).load_state()
    assert Loop(tmp_path / "new", cfg).load_state()["rounds"] == []


@pytest.mark.timeout(240)  # the small setting: ~90 s on 2 shared cores
def test_the_small_setting_runs_end_to_end(tmp_path):
    out = subprocess.run([sys.executable, "-m", "curiosity.cli", "loop", "--small", "--data-dir", str(tmp_path),
                          "--port", str(free_port()), "--grpc-port", str(free_port())],
                         capture_output=True, text=True, timeout=230)
    assert out.returncode == 0, out.stderr[-4000:]
    result = json.loads(out.stdout.strip().splitlines()[-1])
    first, second = result["rounds"]
    assert (first["policy"], second["policy"]) == ("random", "greedy")
    assert first["grasps_collected"] == second["grasps_collected"] == 12
    assert first["promoted"] and first["init_from_model"] is None
    assert second["init_from_model"] == first["model_id"]  # fine-tuned from the served model
    for row in result["rounds"]:
        lo, hi = row["heldout_ci"]
        assert 0.0 <= lo <= row["heldout_success"] <= hi <= 1.0
        assert row["vs_random"]["random_success"] == result["random_success"]
    assert 0.0 <= result["random_ci"][0] <= result["random_success"] <= result["random_ci"][1] <= 1.0
    assert "held-out success" in out.stderr and ("PROMOTED" in out.stderr or "not promoted" in out.stderr)

    db = sqlite3.connect(tmp_path / "curiosity.db")
    # round 1's grasps were chosen by round 0's model through /graspmap, and say so
    rows = db.execute("SELECT json_extract(meta, '$.model_id'), json_extract(meta, '$.p') FROM interactions "
                      "WHERE json_extract(meta, '$.policy') = 'greedy'").fetchall()
    assert len(rows) == 12 and {m for m, _ in rows} == {first["model_id"]} and all(0 <= p <= 1 for _, p in rows)
    source = db.execute("SELECT json_extract(metrics, '$.provenance.init_from_model.model_id') FROM models WHERE id = ?",
                        (second["model_id"],)).fetchone()[0]
    assert source == first["model_id"]  # and the provenance names it

    # run again: both rounds are done, nothing is collected or trained again, the same figures; with
    # --candidates each round's own model is measured too (a promoted one already was), and the
    # served model is the same after
    again = subprocess.run([sys.executable, "-m", "curiosity.cli", "loop", "--small", "--candidates", "--data-dir",
                            str(tmp_path), "--port", str(free_port()), "--grpc-port", str(free_port())],
                           capture_output=True, text=True, timeout=180)
    assert again.returncode == 0, again.stderr[-3000:]
    assert "2 round(s) done" in again.stderr
    rounds = json.loads(again.stdout.strip().splitlines()[-1])["rounds"]
    mine = ("candidate_success", "candidate_ci", "candidate_vs_random", "candidate_per_object")
    assert [{k: v for k, v in row.items() if k not in mine} for row in rounds] == result["rounds"]
    for row in rounds:
        lo, hi = row["candidate_ci"]
        assert 0.0 <= lo <= row["candidate_success"] <= hi <= 1.0
        assert len(row["candidate_per_object"]) == len(row["heldout_per_object"]) == result["heldout_objects"]
        if row["promoted"]:
            assert row["candidate_success"] == row["heldout_success"]
    assert db.execute("SELECT count(*) FROM jobs WHERE kind = 'train'").fetchone()[0] == 2
    served = db.execute("SELECT id FROM models WHERE promoted_at IS NOT NULL ORDER BY promoted_at DESC LIMIT 1").fetchone()[0]
    assert served == rounds[-1]["served"]
