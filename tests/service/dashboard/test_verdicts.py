"""The model page's verdicts and verification as a person reads them, on a model stored as a small
evaluation leaves one: a comparison that could not be computed says so and why, every figure that
loses is named, and a figure never meant to be exact is not checked against the tolerance."""

import pytest

from curiosity.service.models import registry
from curiosity.service.storage.db import Database
from tests.cli.test_verdicts import DEMO_LIKE, few_objects_metrics
from tests.service.dashboard.conftest import AUTH, shot, sign_in
from tests.support import settings_of

VERIFICATION = {
    "embed_ort_vs_torch": 2.1e-6,
    "grasp_ort_vs_torch": 3.4e-7,
    "grasp_dense_vs_patches": 4.2e-7,
    "grasp_turned_bins_vs_patches_mean": 2.13e-2,
    "grasp_some_bins_vs_all": 0.0,
    "tolerance": 1e-4,
}


@pytest.fixture(scope="module")
def small_model(server):
    metrics = (
        few_objects_metrics()
    )  # ours against the random-init root on 3 objects of 3 categories
    metrics["comparisons"]["thumbnail"] = DEMO_LIKE["comparisons"][
        "random_init"
    ]  # category R@k lose
    db = Database(settings_of(server.data_dir, {"CURIOSITY_AUTO_MIGRATE": "false"}))
    with db.session() as session:
        registry.add_model(
            session,
            id="small-eval",
            name="small",
            preset="cpu",
            config={},
            metrics=metrics,
            verification=VERIFICATION,
            artifacts={},
        )
    db.dispose()
    return "small-eval"


def test_the_api_says_what_was_not_computed(api, small_model):
    metrics = api.get(f"/models/{small_model}", headers=AUTH).json()["metrics"]
    figure = metrics["comparisons"]["random_init"]["category"]["mAP"]
    assert figure["verdict"] == "not computed" and figure["diff"] is None
    assert "no held-out category has two or more of the 3 held-out objects" in figure["why"]
    assert (
        "nan" not in metrics["verdicts"]["random_init"]
        and "not computed" in metrics["verdicts"]["random_init"]
    )
    assert "category recall@1 -0.029 [-0.054, -0.005]: loses" in metrics["verdicts"]["thumbnail"]
    listed = next(
        m for m in api.get("/models", headers=AUTH).json()["items"] if m["id"] == small_model
    )
    assert (
        listed["metrics"]["comparisons"]["random_init"]["category"]["mAP"]["verdict"]
        == "not computed"
    )


def test_the_model_page_says_it_and_names_every_loss(page, server, small_model):
    sign_in(page, server, hash_=f"#models/{small_model}")
    page.wait_for_selector(f"#model-detail[data-model-id='{small_model}']:not([hidden])")
    page.locator("#model-verdicts li").first.wait_for()
    missing = page.locator(
        "#model-verdicts li[data-baseline=random_init][data-verdict='not computed']"
    )
    assert missing.count() == 1
    assert missing.inner_text().startswith(
        "ours vs random init on category mAP: not computed: no held-out category"
    )
    assert "NaN" not in page.inner_text("#model-verdicts")
    losses = page.locator("#model-verdicts li[data-baseline=thumbnail][data-verdict=loses]")
    assert [losses.nth(i).get_attribute("data-figure") for i in range(losses.count())] == [
        f"category recall@{k}" for k in (1, 5, 10, 20)
    ]
    assert (
        losses.first.inner_text()
        == "ours loses to thumbnail on category recall@1: -2.9 points [-5.4, -0.5]"
    )
    beats = page.locator("#model-verdicts li[data-baseline=thumbnail][data-figure='category mAP']")
    assert beats.get_attribute("data-verdict") == "beats"
    # the verification: the gated figures checked, the turned head's other bins
    # shown and not checked
    table = page.locator("#verification-table")
    assert table.locator("tr[data-figure=grasp_dense_vs_patches] .ok").count() == 1
    turned = table.locator("tr[data-figure=grasp_turned_bins_vs_patches_mean]")
    assert turned.locator(".ok, .bad").count() == 0
    assert "not an exactness check" in turned.inner_text() and "2.13e-2" in turned.inner_text()
    assert table.locator(".bad").count() == 0 and table.locator(".ok").count() == 4
    shot(page, "model-small-evaluation")
