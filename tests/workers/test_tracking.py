"""Training jobs in a real MLflow tracking store (SQLite backend, through mlflow-skinny), read back
with MLflow's own client: the config as params, the losses over steps, the evaluation figures
with their intervals, the ONNX files and the model card as artifacts, and the tags that tie the
run to its job, model and dataset."""

import pytest

from curiosity.workers.tracking import figures, loss_series, metric_name
from tests.service.dashboard.conftest import SERVE_ENV, TINY, seed_records
from tests.support import AUTH, Server, wait_job

mlflow = pytest.importorskip("mlflow")


def test_figures_are_every_number_by_path_with_intervals_as_two():
    metrics = {
        "ours": {
            "instance": {"recall@1": 0.25},
            "intervals": {"instance": {"recall@1": [0.1, 0.4]}},
        },
        "comparisons": {
            "random_init": {
                "instance": {
                    "mAP": {"diff": 0.02, "low": -0.01, "high": 0.05, "verdict": "inside the noise"}
                }
            }
        },
        "per_object": {"x": [1, 2, 3]},
        "provenance": {"records": 3},
    }
    assert figures(metrics) == {
        "ours.instance.recall_at_1": 0.25,
        "ours.intervals.instance.recall_at_1.low": 0.1,
        "ours.intervals.instance.recall_at_1.high": 0.4,
        "comparisons.random_init.instance.mAP.diff": 0.02,
        "comparisons.random_init.instance.mAP.low": -0.01,
        "comparisons.random_init.instance.mAP.high": 0.05,
    }
    assert metric_name(["loss", "grasp?"]) == "loss.grasp_"


def test_stage_two_steps_follow_stage_one():
    events = [
        {"stage": 1, "step": 1, "steps": 3, "losses": {"grasp": 0.7}},
        {"stage": 1, "step": 3, "steps": 3, "losses": {"grasp": 0.6}},
        {"stage": 2, "step": 2, "steps": 5, "losses": {"grasp": 0.5, "push": 1.2}},
    ]
    assert loss_series(events) == [
        ("loss.grasp", 0.7, 1),
        ("loss.grasp", 0.6, 3),
        ("loss.grasp", 0.5, 5),
        ("loss.push", 1.2, 5),
    ]


def test_a_training_job_appears_in_mlflow_with_its_metrics_and_artifacts(tmp_path):
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    srv = Server(
        tmp_path / "data",
        {**SERVE_ENV, "CURIOSITY_MLFLOW_TRACKING_URI": uri, "CURIOSITY_MLFLOW_EXPERIMENT": "lab"},
    ).start()
    try:
        with srv.client() as c:
            seed_records(c)
            # the cpu preset's network: seconds of training, so that its losses come as several
            # progress events (at most two a second); the tiny one can finish within one
            body = TINY | {"name": "tracked", "preset": "cpu"}
            r = c.post("/jobs/train", json=body, headers=AUTH)
            job = wait_job(c, r.json()["job_id"])
            assert job["status"] == "succeeded", job["error"]
            model = c.get(f"/models/{job['model_id']}", headers=AUTH).json()
            card = c.get(f"/models/{job['model_id']}/card", headers=AUTH).text
            events = c.get(f"/jobs/{job['id']}/events", headers=AUTH).text
    finally:
        srv.stop()
    assert "logged to MLflow as run" in events

    client = mlflow.tracking.MlflowClient(tracking_uri=uri)
    exp = client.get_experiment_by_name("lab")
    # its artifacts under the data directory, not in the worker's working directory
    assert exp.artifact_location == (tmp_path / "data" / "mlruns").resolve().as_uri()
    [run] = client.search_runs([exp.experiment_id])
    assert run.info.run_name == "tracked" and run.info.status == "FINISHED"
    assert (
        run.data.tags["curiosity.job_id"] == job["id"]
        and run.data.tags["curiosity.model_id"] == model["id"]
    )
    assert (
        run.data.tags["curiosity.dataset_fingerprint"] == model["provenance"]["dataset_fingerprint"]
    )
    assert run.data.params["preset"] == "cpu" and run.data.params["stage1_iters"] == "3"
    ours = model["metrics"]["ours"]["instance"]["recall@1"]
    assert run.data.metrics["ours.instance.recall_at_1"] == pytest.approx(ours)
    diff = model["metrics"]["comparisons"]["random_init"]["instance"]["recall@1"]
    assert run.data.metrics["comparisons.random_init.instance.recall_at_1.low"] == pytest.approx(
        diff["low"]
    )
    history = client.get_metric_history(run.info.run_id, "loss.grasp")
    assert len(history) >= 2 and len({m.step for m in history}) == len(history)
    files = {f.path for f in client.list_artifacts(run.info.run_id)}
    assert {"model_card.md", "embed.onnx", "grasp.onnx"} <= files
    local = client.download_artifacts(run.info.run_id, "model_card.md", str(tmp_path))
    assert open(local).read() == card
