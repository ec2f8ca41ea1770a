"""metrics.transfer of a training job and of an evaluation job, through the runner a worker runs:
measured when a set is configured (CURIOSITY_TRANSFER_SET), said to be unavailable, and why, when
none is."""

import pytest

from tests.service.jobs.test_jobs import TINY, seed_records
from tests.support import AUTH, Server
from tests.workers.test_transfer import small_set


@pytest.fixture
def runner_env(monkeypatch, tmp_path):
    from curiosity.service.config import get_settings
    from curiosity.workers import runner

    def use(**env):
        for k, v in env.items():
            monkeypatch.setenv(k, v) if v is not None else monkeypatch.delenv(k, raising=False)
        get_settings.cache_clear()
        runner._parts.cache_clear()
        return runner

    yield use
    get_settings.cache_clear()
    runner._parts.cache_clear()


def test_a_job_measures_its_model_on_the_configured_transfer_set_and_says_why_not_without_one(
    tmp_path, runner_env
):
    path = small_set(tmp_path / "set.npz")
    srv = Server(tmp_path, {"CURIOSITY_START_WORKER": "false"}).start()
    try:
        with srv.client() as client:
            seed_records(client)
            train = client.post("/jobs/train", json=TINY, headers=AUTH).json()["job_id"]
            runner = runner_env(CURIOSITY_DATA_DIR=str(tmp_path), CURIOSITY_TRANSFER_SET=str(path))
            assert runner.run_job(train) == "succeeded"
            model_id = client.get(f"/jobs/{train}", headers=AUTH).json()["model_id"]
            trained = client.get(f"/models/{model_id}", headers=AUTH).json()["metrics"]
            # the same model evaluated again by a worker without a set
            again = client.post("/jobs/evaluate", json={"model_id": model_id}, headers=AUTH).json()[
                "job_id"
            ]
            runner = runner_env(CURIOSITY_TRANSFER_SET=None)
            assert runner.run_job(again) == "succeeded"
            evaluated = client.get(f"/models/{model_id}", headers=AUTH).json()["metrics"]
    finally:
        srv.stop()
    t = trained["transfer"]
    assert t["available"] and t["objects"] == 6 and t["path"] == str(path)
    assert {"ours", "random_init", "colour_histogram", "thumbnail"} <= set(t)
    assert set(t["ours"]) >= {
        "as_rendered",
        "far_viewpoints",
        "colour_shift_varied",
        "colour_shift_plain",
        "probe",
    }
    assert t["comparisons"]["random_init"]["as_rendered"]["recall@1"]["verdict"] in (
        "beats",
        "loses",
        "inside the noise",
    )
    assert trained["ours"]["instance"]  # the world's held-out figures are there as before
    assert (
        set(evaluated["transfer"]) == {"available", "reason"}
        and evaluated["transfer"]["available"] is False
    )
    assert (
        "CURIOSITY_TRANSFER_SET" in evaluated["transfer"]["reason"]
        and evaluated["ours"]["instance"]
    )
