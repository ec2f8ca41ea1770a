"""A loop job's setting, checked before it is queued, and the rule that decides whether a round's
model is served: in-process, on a SQLite database of the test's own."""

import pytest

from curiosity.service.errors import InvalidInput
from curiosity.service.jobs import lifecycle as jobs
from curiosity.service.jobs.loops import DEFAULT_TRAIN, parse_loop_config, promotion


def refused(session, body: dict) -> InvalidInput:
    with pytest.raises(InvalidInput) as e:
        parse_loop_config(session, body)
    return e.value


def test_an_empty_body_is_the_full_setting(session):
    config = parse_loop_config(session, {})
    assert (
        config["rounds"],
        config["grasps_per_round"],
        config["policy"],
        config["heldout_grasps"],
    ) == (4, 300, "curious", 300)
    assert config["train"] == DEFAULT_TRAIN and config["continue_from"] is None


@pytest.mark.parametrize(
    "body, field",
    [
        ({"policy": "bold"}, "policy"),
        ({"rounds": 0}, "rounds"),
        ({"grasps_per_round": "12"}, "grasps_per_round"),  # strict: a number is a JSON number
        ({"explore": 1.5}, "explore"),
        ({"preset": "huge"}, "preset"),
        ({"train": {"stage1_iters": -1}}, "train.stage1_iters"),
        ({"train": {"no_such_field": 1}}, "train.no_such_field"),
        ({"train": {"tasks": ["push"]}}, "train.tasks"),  # a round trains the grasp task alone
        ({"train": {"init_from_model": "m"}}, "train.init_from_model"),  # the loop's to set
        ({"continue_from": "no-such-job"}, "continue_from"),
        ({"surprise": True}, "surprise"),
    ],
)
def test_a_bad_setting_is_refused_naming_its_field(session, body, field):
    assert refused(session, body).field == field


def test_a_loop_goes_on_only_from_a_loop_of_its_own_setting(session):
    small = {"rounds": 1, "grasps_per_round": 12, "policy": "greedy", "heldout_grasps": 8}
    before = jobs.create_job(
        session, kind="loop", config=parse_loop_config(session, small), owner="k"
    ).id
    assert (
        "is queued" in refused(session, small | {"continue_from": before}).detail
    )  # two loops at once would clash
    jobs.cancel(session, before)
    assert (
        parse_loop_config(session, small | {"rounds": 3, "continue_from": before})["continue_from"]
        == before
    )
    assert (
        "another setting"
        in refused(session, small | {"grasps_per_round": 13, "continue_from": before}).detail
    )
    train = jobs.create_job(session, kind="train", config={}, owner="k").id
    assert (
        refused(session, small | {"continue_from": train}).field == "continue_from"
    )  # not a loop job


def test_a_round_whose_auc_fell_is_not_served():
    assert promotion(0, None, None)[0]  # the first model: nothing is served by the loop yet
    assert promotion(2, 0.71, 0.70)[0] and promotion(2, 0.70, 0.70)[0]  # did not fall
    promoted, why = promotion(2, 0.69, 0.70)
    assert not promoted and "fell" in why and "0.690 < 0.700" in why
    assert (
        not promotion(1, None, 0.7)[0] and not promotion(1, 0.7, None)[0]
    )  # not measured: not shown not to fall
