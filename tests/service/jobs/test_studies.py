"""A study (one training job per variant, compiled into one table) and a model's analysis."""

import time

from tests.service.jobs.test_jobs import FAST_LEASE, seed_records
from tests.support import AUTH, wait_job
from tests.support import Server


def test_study_compiles_the_comparison_and_analysis_finds_units(tmp_path):
    srv = Server(tmp_path, FAST_LEASE).start()
    try:
        with srv.client() as c:
            seed_records(c, n=24, eval_objects=6)
            body = {"stage1_iters": 2, "stage2_cycles": 2, "batch_size": 4, "variants": ["all_tasks", "except_grasp"]}
            r = c.post("/jobs/study", json=body, headers=AUTH)
            assert r.status_code == 202, r.text
            study_id = r.json()["study_id"]
            assert c.post("/jobs/study", json={"variants": ["everything"]}, headers=AUTH).status_code == 422
            deadline = time.monotonic() + 400
            while (state := c.get(f"/studies/{study_id}", headers=AUTH).json())["status"] != "done":
                assert time.monotonic() < deadline, state
                time.sleep(1)
            methods = [row["method"] for row in state["table"]["rows"]]
            assert methods == ["all_tasks", "except_grasp", "random-init root", "colour histogram"]
            markdown = c.get(f"/studies/{study_id}/table", params={"format": "md"}, headers=AUTH).text
            assert markdown.startswith("| method |") and "except_grasp" in markdown
            csv = c.get(f"/studies/{study_id}/table", params={"format": "csv"}, headers=AUTH).text
            assert csv.splitlines()[0].startswith("method,inst_R@1")
            model_id = state["jobs"]["all_tasks"]["model_id"]
            model = c.get(f"/models/{model_id}", headers=AUTH).json()
            assert model["metrics"]["study"]["id"] == study_id and model["name"] == "all_tasks"

            assert c.get(f"/models/{model_id}/analysis", headers=AUTH).json()["status"] == "missing"
            job_id = c.post(f"/models/{model_id}/analysis", headers=AUTH).json()["job_id"]
            job = wait_job(c, job_id)
            assert job["status"] == "succeeded", job["error"]
            analysis = c.get(f"/models/{model_id}/analysis", headers=AUTH).json()
            assert analysis["status"] == "ready"
            assert {u["layer"] for u in analysis["units"]} == {"conv4", "conv5"}
            unit = analysis["units"][0]
            assert len(unit["top"]) > 0 and len(unit["top"][0]["box"]) == 4 and unit["receptive_field"] > 0
            acts = [t["activation"] for t in unit["top"]]
            assert acts == sorted(acts, reverse=True)
            assert analysis["neighbors"] and analysis["neighbors"][0]["neighbors"]
    finally:
        srv.stop()
