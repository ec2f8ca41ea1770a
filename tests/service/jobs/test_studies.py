"""A study (one training job per variant, compiled into one table) and a model's analysis."""

import time

from tests.service.jobs.test_jobs import FAST_LEASE, seed_records
from tests.support import AUTH, Server, wait_job


def test_study_compiles_the_comparison_and_analysis_finds_units(tmp_path):
    srv = Server(tmp_path, FAST_LEASE).start()
    try:
        with srv.client() as c:
            seed_records(c, n=24, eval_objects=6)
            body = {
                "preset": "tiny",
                "stage1_iters": 2,
                "stage2_cycles": 2,
                "batch_size": 4,
                "grasp_distill_steps": 2,
                "variants": ["all_tasks", "except_grasp"],
                "seeds": [0, 1],
            }
            r = c.post("/jobs/study", json=body, headers=AUTH)
            assert r.status_code == 202, r.text
            study_id = r.json()["study_id"]
            assert set(r.json()["jobs"]) == {
                "all_tasks/seed0",
                "all_tasks/seed1",
                "except_grasp/seed0",
                "except_grasp/seed1",
            }
            assert (
                c.post("/jobs/study", json={"variants": ["everything"]}, headers=AUTH).status_code
                == 422
            )
            for seeds in ([], [1, 1], ["0"], [True], list(range(11))):
                r = c.post("/jobs/study", json={"seeds": seeds}, headers=AUTH)
                assert r.status_code == 422 and "seeds" in r.text, (seeds, r.text)
            deadline = time.monotonic() + 400
            while (state := c.get(f"/studies/{study_id}", headers=AUTH).json())["status"] != "done":
                assert time.monotonic() < deadline, state
                time.sleep(1)
            table = state["table"]
            methods = [row["method"] for row in table["rows"]]
            assert methods == [
                "all_tasks",
                "except_grasp",
                "random-init root",
                "colour histogram",
                "8x8 thumbnail",
            ]
            assert [row["seeds"] for row in table["rows"]] == [
                2,
                2,
                3,
                None,
                None,
            ]  # random init: 3 inits
            assert (
                table["n_objects"] == 6 and table["rows"][0]["inst_recall@1"].count("[") == 1
            )  # "0.500 [0.167, 0.833]"
            assert any(
                c.startswith("all_tasks vs random_init: inst recall@1 ")
                for c in table["comparisons"]
            )
            assert (
                table["rows"][0]["vs_random_init"]
                .split("; ")[0]
                .endswith(("beats", "loses", "inside the noise"))
            )
            markdown = c.get(
                f"/studies/{study_id}/table", params={"format": "md"}, headers=AUTH
            ).text
            assert (
                markdown.startswith("| method | seeds |")
                and "except_grasp" in markdown
                and "6 held-out objects" in markdown
            )
            csv = c.get(f"/studies/{study_id}/table", params={"format": "csv"}, headers=AUTH).text
            assert csv.splitlines()[0].startswith("method,seeds,inst_recall@1")
            model_id = state["jobs"]["all_tasks/seed1"]["model_id"]
            model = c.get(f"/models/{model_id}", headers=AUTH).json()
            assert (
                model["metrics"]["study"]["id"] == study_id and model["name"] == "all_tasks/seed1"
            )
            assert (
                model["config"]["seed"] == 1 and model["config"]["head_only"] == []
            )  # the paper's rows
            r = c.post("/jobs/study", json={"head_only": ["poke"]}, headers=AUTH)
            assert r.status_code == 422 and "head_only" in r.text

            assert c.get(f"/models/{model_id}/analysis", headers=AUTH).json()["status"] == "missing"
            job_id = c.post(f"/models/{model_id}/analysis", headers=AUTH).json()["job_id"]
            job = wait_job(c, job_id)
            assert job["status"] == "succeeded", job["error"]
            analysis = c.get(f"/models/{model_id}/analysis", headers=AUTH).json()
            assert analysis["status"] == "ready"
            assert {u["layer"] for u in analysis["units"]} == {"conv4", "conv5"}
            unit = analysis["units"][0]
            assert (
                len(unit["top"]) > 0
                and len(unit["top"][0]["box"]) == 4
                and unit["receptive_field"] > 0
            )
            acts = [t["activation"] for t in unit["top"]]
            assert acts == sorted(acts, reverse=True)
            assert analysis["neighbors"] and analysis["neighbors"][0]["neighbors"]
    finally:
        srv.stop()
