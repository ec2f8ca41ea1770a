"""A study's body is checked before anything is stored: variants are names the study knows and
seeds distinct integers, whatever JSON arrives in their place (a 422 naming the field, never a
500). In-process, on the app of tests/service/jobs/test_ownership.py."""

import pytest

from tests.service.jobs.test_ownership import ADMIN, app  # noqa: F401 (app: a fixture)

BAD = {
    "a variant that is an object": ({"variants": [{"a": 1}]}, "variants"),
    "a variant that is a list": ({"variants": [["all_tasks"]]}, "variants"),
    "a variant that is true": ({"variants": [True]}, "variants"),
    "variants that are one object": ({"variants": {"all_tasks": 1}}, "variants"),
    "a seed that is an object": ({"variants": ["identity_only"], "seeds": [{}]}, "seeds"),
    "a seed that is a list": ({"variants": ["identity_only"], "seeds": [[0]]}, "seeds"),
    "a seed twice": ({"variants": ["identity_only"], "seeds": [1, 1]}, "seeds"),
}


@pytest.mark.parametrize("body, field", BAD.values(), ids=BAD.keys())
def test_a_study_body_that_is_not_names_and_integers_is_422_naming_the_field(
    app,  # noqa: F811
    body,
    field,
):
    r = app.post("/jobs/study", json=body, headers=ADMIN)
    assert r.status_code == 422, r.text
    assert r.json()["errors"][0]["field"] == field
    assert app.get("/jobs", headers=ADMIN).json()["items"] == []  # nothing stored
