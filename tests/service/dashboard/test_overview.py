"""The dashboard's files, the key gate and the overview page, in a real browser."""

import httpx

from tests.service.dashboard.conftest import shot, sign_in


def test_static_files_are_served_without_a_key_and_nothing_else_is(server):
    r = httpx.get(server.url + "/")
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/html")
    assert '<script src="/dashboard/app.js"' in r.text
    for name, kind in (
        ("app.js", "text/javascript"),
        ("charts.js", "text/javascript"),
        ("app.css", "text/css"),
        ("favicon.svg", "image/svg+xml"),
    ):
        r = httpx.get(f"{server.url}/dashboard/{name}")
        assert r.status_code == 200 and r.headers["content-type"].startswith(kind), name
    for bad in (
        "/dashboard/nope.js",
        "/dashboard/..%2Fapi%2Fapp.py",
        "/dashboard/%2e%2e%2fconfig.py",
    ):
        r = httpx.get(server.url + bad)
        assert r.status_code == 404 and r.headers["content-type"] == "application/problem+json", bad
    assert httpx.get(server.url + "/stats").status_code == 401  # the data still needs a key


def test_no_key_no_data(page, server):
    calls = []
    page_files = lambda url: "/dashboard/" in url or url == server.url + "/"
    page.on("request", lambda req: None if page_files(req.url) else calls.append(req.url))
    page.goto(server.url + "/#jobs")
    page.wait_for_selector("#page-login:not([hidden])")
    assert page.is_hidden("#tabs") and page.is_hidden("#page-jobs")
    page.wait_for_timeout(500)
    assert [
        u for u in calls if not u.endswith("favicon.ico")
    ] == []  # not one API call without a key
    shot(page, "login")


def test_a_wrong_key_is_refused_readably(page, server):
    sign_in(page, server, key="not-a-key")
    page.wait_for_selector("#error:not([hidden])")
    assert "401" in page.inner_text("#error-title") and "refused" in page.inner_text("#error-title")
    assert page.inner_text("#error-detail").strip()  # the problem's detail, not an empty banner
    page.wait_for_selector("#page-login:not([hidden])")
    assert page.evaluate("sessionStorage.getItem('curiosity.key')") is None
    shot(page, "wrong-key")


def test_overview_shows_counts_per_kind_robot_and_day_and_sample_images(page, server, api):
    stats = api.get("/stats", headers={"Authorization": "Bearer test-admin-key"}).json()
    sign_in(page, server)
    page.wait_for_selector("#count-cards .count[data-kind=total]")
    for kind in ("grasp", "push", "poke", "views"):
        value = page.inner_text(f"#count-cards .count[data-kind={kind}] .value")
        assert int(value) == stats["counts"][kind] == server.counts[kind]
    assert int(page.inner_text("#count-cards .count[data-kind=total] .value")) == stats["total"]
    # per robot: one bar for sim-1; per day: by the day each record arrived (all today; the
    # simulator's captured_at is one fixed day, 2026-12-12, whatever the day)
    assert page.locator("#robots-chart rect.bar[data-group=sim-1]").count() == 1
    today = next(iter(stats["received_per_day"]))
    assert (
        list(stats["received_per_day"]) == [today]
        and sum(stats["received_per_day"][today].values()) == stats["total"]
    )
    page.wait_for_selector(f"#timeline-chart rect.bar[data-group='{today}']")
    assert page.locator("#timeline-chart rect.bar").count() == 4  # one stack of the four kinds
    assert "received" in page.inner_text("#timeline-note")
    assert "eval-0" in page.inner_text("#objects-list")
    # sample images, fetched with the key and decoded
    page.wait_for_function("""() => { const imgs = [...document.querySelectorAll('#samples img')];
        return imgs.length >= 4 && imgs.every(i => i.complete && i.naturalWidth > 0); }""")
    shot(page, "overview")
    # the key lives in this tab's session only; forgetting it hides everything again
    assert page.evaluate("sessionStorage.getItem('curiosity.key')") == "test-admin-key"
    page.click("#sign-out")
    page.wait_for_selector("#page-login:not([hidden])")
    assert (
        page.is_hidden("#page-overview")
        and page.evaluate("sessionStorage.getItem('curiosity.key')") is None
    )


def test_the_objects_list_says_how_many_it_leaves_out(page, server):
    """A fleet with 160 objects: the chips of those with the most records, and how many more."""

    def many_objects(route):
        answer = route.fetch()
        stats = answer.json() | {
            "objects": {f"obj-{i}": 200 - i for i in range(50)},
            "objects_total": 160,
        }
        route.fulfill(response=answer, json=stats)

    page.route("**/stats*", many_objects)
    sign_in(page, server)
    page.wait_for_selector("#objects-list .chip")
    assert page.locator("#objects-list .chip").count() == 50
    assert "and 110 more" in page.inner_text("#objects-list")
    assert page.inner_text("#objects-note").startswith("160 objects")


def test_a_narrow_screen_shows_every_tab_without_overflowing(browser, server):
    """A 420 px wide phone: the page is no wider than the screen, and every tab can be reached."""
    context = browser.new_context(viewport={"width": 420, "height": 800})
    try:
        page = context.new_page()
        sign_in(page, server)
        page.wait_for_selector("#count-cards .count[data-kind=total]")
        assert page.evaluate("document.documentElement.scrollWidth") <= 420
        for tab in ("overview", "jobs", "models", "try", "analysis"):
            box = page.locator(f"nav a[data-tab={tab}]").bounding_box()
            assert box is not None and box["height"] > 0, tab
        page.click("nav a[data-tab=jobs]")
        page.wait_for_selector("#page-jobs:not([hidden])")
        assert page.evaluate("document.documentElement.scrollWidth") <= 420
    finally:
        context.close()
