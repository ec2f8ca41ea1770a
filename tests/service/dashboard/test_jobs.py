"""The jobs page in a real browser: start a job from the form, watch its progress bar move and its
loss curves grow from the server-sent events, see a bad config's problem, cancel a running job."""

from tests.service.dashboard.conftest import AUTH, shot, sign_in

RECORD_PROGRESS = """() => { window.__seen = [];
  const bar = document.querySelector('#job-detail-progress');
  window.__timer = setInterval(() => {
    const v = Number(bar.value);
    if (window.__seen[window.__seen.length - 1] !== v) window.__seen.push(v);
  }, 25); }"""


def fill_form(page, **fields):
    for name, value in fields.items():
        page.fill(f"#train-form input[name={name}]", str(value))


def test_start_a_job_from_the_form_and_watch_it(page, server, api):
    sign_in(page, server, hash_="#jobs")
    page.wait_for_selector("#page-jobs:not([hidden])")
    fill_form(
        page,
        stage1_iters=8,
        stage2_cycles=8,
        batch_size=4,
        seed=3,
        grasp_distill_steps=2,
        name="from the form",
    )
    page.evaluate(RECORD_PROGRESS)
    page.click("#train-submit")
    page.wait_for_selector("#job-detail-body:not([hidden])")
    job_id = page.inner_text("#job-detail-id").strip()
    # the job the server holds is the one the form described
    job = api.get(f"/jobs/{job_id}", headers=AUTH).json()
    config = job["config"]
    assert (config["stage1_iters"], config["stage2_cycles"], config["grasp_distill_steps"]) == (
        8,
        8,
        2,
    )
    assert (
        job["config"]["batch_size"] == 4
        and job["config"]["seed"] == 3
        and job["config"]["name"] == "from the form"
    )
    assert (
        sorted(job["config"]["tasks"]) == ["grasp", "identity", "poke", "push"]
        and job["config"]["evaluate"] is True
    )

    # a loss curve appears while it runs (stage 1 trains the grasp task alone)
    page.wait_for_selector(".loss-chart polyline[data-task=grasp]", timeout=120_000)
    shot(page, "jobs-running")
    page.wait_for_selector("#job-detail-status.succeeded", timeout=150_000)
    page.wait_for_function("document.querySelector('#job-detail-progress').value === 1")
    seen = page.evaluate("clearInterval(window.__timer), window.__seen")
    assert seen[0] == 0 and seen[-1] == 1 and seen == sorted(seen), seen
    assert any(0 < v < 1 for v in seen), f"the bar jumped from 0 to 1: {seen}"

    # one chart, every task its line (with as many points as the events it got) and its legend entry
    tasks = (
        "grasp",
        "push",
        "poke",
        "identity",
        "distill",
    )  # distill: the grasp map taught to the served head
    assert (
        page.locator(".loss-chart svg").count() == 1
        and page.locator(".loss-chart svg").is_visible()
    )
    for task in tasks:
        line = page.locator(f".loss-chart polyline[data-task={task}]")
        assert line.count() == 1, task
        assert int(line.get_attribute("data-points")) >= 1
    assert int(page.get_attribute(".loss-chart polyline[data-task=grasp]", "data-points")) >= 2
    assert (
        page.locator(".loss-chart polyline[data-task=grasp]").get_attribute("points").count(",")
        >= 2
    )
    assert page.locator(".loss-chart polyline[data-task=grasp]").is_visible()
    legend = page.eval_on_selector_all(
        ".loss-chart .legend-entry", "gs => gs.map(g => g.dataset.name)"
    )
    assert legend == list(tasks)
    # labelled axes with values on their ticks; the loss axis logarithmic exactly when it says so
    scale = page.get_attribute(".loss-chart svg", "data-scale")
    y_label = page.text_content(".loss-chart .y-label")
    assert y_label == ("loss (log scale)" if scale == "log" else "loss")
    assert page.text_content(".loss-chart .x-label").startswith("training progress")
    x_ticks = page.eval_on_selector_all(".loss-chart .x-tick", "ns => ns.map(n => n.textContent)")
    assert x_ticks == ["0%", "25%", "50%", "75%", "100%"]
    ticks = page.eval_on_selector_all(
        ".loss-chart .y-tick", "ns => ns.map(n => Number(n.dataset.value))"
    )
    assert len(ticks) >= 3 and ticks == sorted(ticks)
    losses = [v for pts in page.evaluate("jobsPage.losses").values() for _, v in pts]
    assert ticks[0] <= min(losses) and max(losses) <= ticks[-1]  # the axis covers every loss drawn
    if scale == "log":
        assert max(losses) / min(losses) >= 10
    assert page.locator(".loss-chart .y-tick").first.is_visible()
    job = api.get(f"/jobs/{job_id}", headers=AUTH).json()
    assert page.inner_text("#job-detail-model-link") == job["model_id"]
    row = page.locator(f"#jobs-table tr[data-job-id='{job_id}'][data-status=succeeded]")
    row.wait_for(
        timeout=5_000
    )  # the list follows the stream's status event at once, not at its next poll
    assert "100%" in row.inner_text()
    assert "dataset loaded" in page.text_content("#job-log")
    shot(page, "jobs-succeeded")


def test_a_bad_config_shows_the_problem_and_names_the_field(page, server, api):
    before = len(api.get("/jobs", headers=AUTH).json()["items"])
    sign_in(page, server, hash_="#jobs")
    page.wait_for_selector("#page-jobs:not([hidden])")
    for box in page.locator("#train-form input[name=task]").all():
        box.uncheck()
    page.click("#train-submit")
    page.wait_for_selector("#error:not([hidden])")
    assert "Starting the job" in page.inner_text("#error-title") and "422" in page.inner_text(
        "#error-title"
    )
    assert page.inner_text("#error-detail").startswith(
        "tasks: "
    )  # the problem's detail, naming the field
    shot(page, "jobs-422")
    assert len(api.get("/jobs", headers=AUTH).json()["items"]) == before


def test_cancel_a_running_job(page, server, api):
    sign_in(page, server, hash_="#jobs")
    page.wait_for_selector("#page-jobs:not([hidden])")
    fill_form(page, stage1_iters=100000, batch_size=4)
    page.uncheck("#train-form input[name=evaluate]")
    page.click("#train-submit")
    page.wait_for_selector("#job-detail-status.running", timeout=60_000)
    page.wait_for_selector(".loss-chart polyline[data-task=grasp]", timeout=60_000)
    job_id = page.inner_text("#job-detail-id").strip()
    page.click("#job-detail-cancel")
    page.wait_for_selector("#job-detail-status.canceled", timeout=60_000)
    job = api.get(f"/jobs/{job_id}", headers=AUTH).json()
    assert (
        job["status"] == "canceled"
        and job["model_id"] is None
        and job["config"]["evaluate"] is False
    )
    page.locator(f"#jobs-table tr[data-job-id='{job_id}'][data-status=canceled]").wait_for()
    assert page.is_hidden("#job-detail-cancel")
    shot(page, "jobs-canceled")


def test_start_a_loop_from_the_form_watch_its_rounds_and_cancel_it(page, server, api):
    sign_in(page, server, hash_="#jobs")
    page.wait_for_selector("#page-jobs:not([hidden])")
    for name, value in {
        "rounds": 20,
        "grasps_per_round": 8,
        "heldout_grasps": 6,
        "stage1_iters": 4,
        "seed": 1,
    }.items():
        page.fill(f"#loop-form input[name={name}]", str(value))
    page.select_option("#loop-form select[name=policy]", "greedy")
    page.select_option(
        "#loop-form select[name=grasp_angles]", "bins"
    )  # one pass a map, no distillation: quick
    page.click("#loop-submit")
    page.wait_for_selector("#job-detail-body:not([hidden])")
    job_id = page.inner_text("#job-detail-id").strip()
    config = api.get(f"/jobs/{job_id}", headers=AUTH).json()["config"]
    assert (
        config["rounds"],
        config["grasps_per_round"],
        config["heldout_grasps"],
        config["policy"],
    ) == (20, 8, 6, "greedy")
    assert (
        config["train"] == {"stage1_iters": 4, "stage2_cycles": 0, "grasp_angles": "bins"}
        and config["seed"] == 1
    )

    # round 0 ends: its row in the table and its bars (the served model and the random sampler,
    # each with its interval) on the chart, from the job's `round` event
    page.wait_for_selector("#loop-table tbody tr[data-round='0']", timeout=240_000)
    row = page.inner_text("#loop-table tbody tr[data-round='0']")
    assert "random" in row and "new model" in row and "[" in row
    assert (
        page.locator("#loop-chart rect.bar").count() == 2
        and page.locator("#loop-chart path.errorbar").count() == 2
    )
    assert page.locator("#loop-chart").is_visible()
    assert page.is_hidden(
        "#job-losses"
    )  # a loop's rounds train in jobs of their own, linked from their rows
    link = page.get_attribute("#loop-table tbody tr[data-round='0'] a", "href")
    assert (
        link.startswith("#jobs/")
        and api.get(f"/jobs/{link.removeprefix('#jobs/')}", headers=AUTH).json()["kind"] == "train"
    )
    shot(page, "jobs-loop-round")

    page.click("#job-detail-cancel")  # the loop, and the round's training job it runs
    page.wait_for_selector("#job-detail-status.canceled", timeout=120_000)
    assert api.get(f"/jobs/{job_id}", headers=AUTH).json()["status"] == "canceled"
    children = [
        j
        for j in api.get("/jobs", headers=AUTH).json()["items"]
        if (j["config"] or {}).get("loop_id") == job_id
    ]
    assert children and all(j["status"] in ("succeeded", "canceled") for j in children)
    assert (
        page.locator("#loop-table tbody tr[data-round='0']").count() == 1
    )  # what was done stays on the page
