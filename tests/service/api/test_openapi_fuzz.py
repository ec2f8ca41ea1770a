"""A bounded schemathesis run against a live server: every operation of the OpenAPI document, with
generated (valid and invalid) parameters and bodies and an admin key. No answer is a 5xx, and every
answer matches what the document says of it. (Hypothesis drives schemathesis's strategies directly:
its pytest plugin does not load under this pytest.)"""

import time

import pytest
import schemathesis
from hypothesis import HealthCheck, given, settings
from hypothesis.errors import Unsatisfiable
from schemathesis.checks import not_a_server_error, response_schema_conformance
from schemathesis.generation import GenerationMode

from tests.support import ADMIN_KEY, NO_WORKER, Server, record, rest_post

AUTH = {"Authorization": f"Bearer {ADMIN_KEY}"}
EXAMPLES_PER_OPERATION = {
    GenerationMode.POSITIVE: 10,
    GenerationMode.NEGATIVE: 5,
}  # bounded: ~2 min on 2 cores


@pytest.fixture(scope="module")
def live(tmp_path_factory):
    srv = Server(
        tmp_path_factory.mktemp("fuzz"), {**NO_WORKER, "CURIOSITY_BODY_TIMEOUT_S": "2"}
    ).start()
    with srv.client() as client:
        for k in range(8):
            rest_post(client, *record(["grasp", "push", "poke", "views"][k % 4], seed=k))
    yield srv
    srv.stop()


@pytest.mark.timeout(900)
@pytest.mark.parametrize("mode", [GenerationMode.POSITIVE, GenerationMode.NEGATIVE])
def test_no_answer_is_a_server_error(live, mode):
    schema = schemathesis.openapi.from_url(live.url + "/openapi.json")
    operations = [result.ok() for result in schema.get_all_operations()]
    assert len(operations) > 20
    failures, calls, slow = [], 0, []
    for operation in operations:

        @settings(
            max_examples=EXAMPLES_PER_OPERATION[mode],
            deadline=None,
            derandomize=True,
            database=None,
            suppress_health_check=list(HealthCheck),
        )
        @given(case=operation.as_strategy(generation_mode=mode))
        def run(case):
            nonlocal calls
            calls += 1
            start = time.monotonic()
            response = case.call(base_url=live.url, headers=AUTH, timeout=15)
            slow.append((time.monotonic() - start, case.operation.label, response.status_code))
            # this server has no promoted model (no worker): inference answering that 503 is right
            unpromoted = response.status_code == 503 and "no model is promoted" in response.text
            checks = (
                [response_schema_conformance]
                if unpromoted
                else [not_a_server_error, response_schema_conformance]
            )
            try:
                case.validate_response(response, checks=checks)
            except Exception as e:  # noqa: BLE001
                # collected: one report of every operation that fails
                failures.append(f"{case.operation.label}: {response.status_code} {str(e)[:300]}")

        try:
            run()
        except (
            Unsatisfiable
        ):  # nothing of this operation can be made invalid (no parameters, no body)
            assert mode == GenerationMode.NEGATIVE
    assert calls >= len(operations)
    print(
        f"{mode.value}: {calls} calls over {len(operations)} operations; slowest", sorted(slow)[-3:]
    )
    assert failures == [], "\n".join(failures[:20])
