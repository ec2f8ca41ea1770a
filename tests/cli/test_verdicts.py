"""The comparisons with the baselines in words, as the demo, its report and the API say them: a
figure that cannot be computed says so and why, and every figure that loses is named."""

import json

import numpy as np
import pytest

from curiosity.cli import report
from curiosity.cli.demo import verdict_lines
from curiosity.service.models import verdicts
from curiosity.workers import evaluate


def stored(value):
    """As the job stores metrics: JSON, a NaN (nothing to measure) written as null."""
    return json.loads(json.dumps(value).replace("NaN", "null"))


def few_objects_metrics() -> dict:
    """A small demo's evaluation: 3 held-out objects of 3 categories, 2 views each. No category has
    a second object, so no category query has a positive and no category figure can be computed."""
    rng = np.random.default_rng(0)
    object_ids = np.repeat(np.array(["o1", "o2", "o3"]), 2)
    categories = np.repeat(np.array(["mug", "can", "box"]), 2)
    metrics = {}
    for name in ("ours", "random_init"):
        scores = evaluate.query_scores(rng.normal(size=(6, 8)), object_ids, categories)
        metrics[name] = evaluate.summarise(scores, object_ids, None)
    metrics["comparisons"] = evaluate.comparisons(metrics)
    metrics["verdicts"] = {n: evaluate.headline(c, n) for n, c in metrics["comparisons"].items()}
    return stored(metrics)


def test_a_comparison_that_cannot_be_computed_says_so_and_why():
    metrics = few_objects_metrics()
    raw = metrics["comparisons"]["random_init"]["category"]["mAP"]
    assert raw["diff"] is None  # stored with no figure ...
    lines = verdict_lines(metrics)  # ... and said without a crash
    assert len(lines) == 3
    category = [line for line in lines if "category mAP" in line]
    assert category == [
        "ours vs random-init root on category mAP: NOT COMPUTED: no held-out category has two or "
        "more of the 3 held-out objects: a category query needs another object of its category "
        "(evaluate on more held-out objects)"
    ]
    assert not any("nan" in line.lower() or "None" in line for line in lines)
    assert not any("NOT distinguishable" in line for line in category)


def test_the_api_form_marks_it_and_rebuilds_the_sentences():
    metrics = few_objects_metrics()
    assert (
        "category mAP: not computed (too few held-out objects to resample)"
        in metrics["verdicts"]["random_init"]
    )
    marked = verdicts.marked(metrics)
    figure = marked["comparisons"]["random_init"]["category"]["mAP"]
    assert (
        figure["verdict"] == "not computed"
        and "no held-out category has two or more" in figure["why"]
    )
    assert marked["comparisons"]["random_init"]["instance"]["mAP"]["verdict"] != "not computed"
    sentence = marked["verdicts"]["random_init"]
    assert sentence.startswith("against the random-init root: instance recall@1 ")
    assert "category mAP not computed: no held-out category" in sentence and "nan" not in sentence
    assert "why" not in metrics["comparisons"]["random_init"]["category"]["mAP"]  # marked is a copy


def test_one_object_scored_is_no_interval():
    """A bootstrap over one object is an interval of width 0: not a verdict."""
    metrics = few_objects_metrics()
    for name in ("ours", "random_init"):
        po = metrics[name]["per_object"]["instance"]["mAP"]
        metrics[name]["per_object"]["instance"]["mAP"] = [po[0], None, None]
    metrics["comparisons"]["random_init"]["instance"]["mAP"] = {
        "diff": 0.1,
        "low": 0.1,
        "high": 0.1,
        "verdict": "beats",
    }
    figure = verdicts.marked(metrics)["comparisons"]["random_init"]["instance"]["mAP"]
    assert figure["verdict"] == "not computed"
    assert figure["why"].startswith(
        "only 1 of the 3 held-out objects scored on instance mAP: a paired interval needs 2"
    )


def figure(diff: float, low: float, high: float) -> dict:
    return {"diff": diff, "low": low, "high": high, "verdict": evaluate.verdict(low, high)}


# the demo's comparison with the random-init root: category mAP beats it, category R@k all lose
DEMO_LIKE = {
    "comparisons": {
        "random_init": {
            "instance": {
                "recall@1": figure(0.04, 0.01, 0.07),
                "recall@5": figure(0.02, -0.01, 0.05),
                "recall@10": figure(0.01, -0.01, 0.03),
                "recall@20": figure(0.0, -0.01, 0.01),
                "mAP": figure(0.03, 0.01, 0.05),
            },
            "category": {
                "recall@1": figure(-0.029, -0.054, -0.005),
                "recall@5": figure(-0.02, -0.04, -0.001),
                "recall@10": figure(-0.015, -0.03, -0.002),
                "recall@20": figure(-0.01, -0.02, -0.001),
                "mAP": figure(0.007, 0.001, 0.013),
            },
        }
    }
}


def test_every_figure_that_loses_is_named():
    lines = verdict_lines(DEMO_LIKE)
    assert (
        "ours BEATS random-init root on category mAP: +0.007 [+0.001, +0.013] (paired, 95%)"
        in lines
    )
    losses = [line for line in lines if "LOSES TO" in line]
    assert losses == [
        f"ours LOSES TO random-init root on category recall@{k}: {text} (paired, 95%)"
        for k, text in (
            (1, "-0.029 [-0.054, -0.005]"),
            (5, "-0.020 [-0.040, -0.001]"),
            (10, "-0.015 [-0.030, -0.002]"),
            (20, "-0.010 [-0.020, -0.001]"),
        )
    ]
    # a figure inside the noise that is no headline is not listed: only the losses are added
    assert not any("instance recall@5" in line for line in lines)
    sentence = verdicts.marked(DEMO_LIKE)["verdicts"]["random_init"]
    assert "category recall@1 -0.029 [-0.054, -0.005]: loses" in sentence


@pytest.mark.parametrize("metrics", [DEMO_LIKE, "few"])
def test_the_report_names_them_too(tmp_path, metrics):
    metrics = few_objects_metrics() if metrics == "few" else DEMO_LIKE
    png = report.MISSING.encode()  # the images are not looked at here
    model = {"id": "m1", "preset": "cpu", "metrics": metrics}
    result = {
        "thumbs": {},
        "neighbors": [],
        "graspmap": {"best": {"u": 1.0, "v": 2.0, "theta_deg": 0.0, "p": 0.5}},
        "query": {"object_id": "o1"},
        "query_image": png,
        "overlay": png,
    }
    lines = verdict_lines(metrics)
    page = report.write_report(
        tmp_path / "r.html",
        {"counts": {}},
        {"snapshot": {}},
        model,
        result,
        "",
        [],
        verdicts=lines,
        grasp=None,
    ).read_text()
    for line in lines:
        assert f"<li>{line}</li>" in page
    assert "nan" not in page.replace("nanoseconds", "").lower().split("data:image")[0]
