"""POST /jobs/train with init_from_model: a stored model of the job's own network, or a 422 naming
it (the run starting from its weights: tests/workers/test_fine_tune.py; a job doing it:
tests/cli/test_loop.py)."""

from tests.support import AUTH, NO_WORKER, Server, record, rest_post, settings_of, store_tiny_model


def test_init_from_model_must_name_a_stored_model_of_this_network(tmp_path):
    srv = Server(tmp_path, NO_WORKER).start()
    try:
        with srv.client() as client:
            rec, images = record("grasp", seed=0)
            rest_post(client, rec, images)
            tiny = store_tiny_model(
                settings_of(tmp_path, NO_WORKER)
            )  # the tests' tiny network, a bins head
            cases = [
                (
                    "0e9a7c51-0000-4000-8000-000000000000",
                    "no model with id 0e9a7c51-0000-4000-8000-000000000000",
                ),
                (tiny, f"model {tiny} has input_size 57, this job 107"),
            ]
            for model_id, words in cases:
                r = client.post(
                    "/jobs/train",
                    json={"tasks": ["grasp"], "init_from_model": model_id},
                    headers=AUTH,
                )
                assert r.status_code == 422, r.text
                assert "init_from_model" in r.json()["detail"] and words in r.json()["detail"], (
                    r.text
                )
            r = client.post(
                "/jobs/train", json={"tasks": ["grasp"], "init_from_model": 7}, headers=AUTH
            )
            assert r.status_code == 422 and "init_from_model" in r.text
            assert client.get("/jobs", headers=AUTH).json()["items"] == []  # nothing was queued
    finally:
        srv.stop()
