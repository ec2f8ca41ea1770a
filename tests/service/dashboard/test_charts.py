"""The dashboard's charts and number formatting on their own, in a real browser (no server): each
chart is drawn from known data and read back from the page: axis labels, ticks with values, a
legend, one line per task on a log axis where losses span decades, bar values and whiskers."""

from pathlib import Path

import pytest

from tests.service.dashboard.conftest import ARTIFACTS

DASHBOARD = Path(__file__).resolve().parents[3] / "service" / "dashboard"

SPREAD = {
    "grasp": [[0.1, 0.69], [0.3, 0.2], [0.6, 0.05]],
    "push": [[0.5, 2.0], [1.0, 0.5]],
    "identity": [[0.5, 0.3], [0.75, 0.01], [1.0, 0.004]],
}


@pytest.fixture
def blank(browser):
    context = browser.new_context(viewport={"width": 900, "height": 700})
    pg = context.new_page()
    errors = []
    pg.on("pageerror", lambda e: errors.append(str(e)))
    pg.set_content(
        '<!doctype html><html><body><div id="c" style="width:640px"></div></body></html>'
    )
    pg.add_style_tag(path=str(DASHBOARD / "app.css"))
    for name in ("format.js", "charts.js"):
        pg.add_script_tag(path=str(DASHBOARD / name))
    yield pg
    context.close()
    assert not errors, errors


def texts(pg, selector: str) -> list[str]:
    return pg.eval_on_selector_all(selector, "ns => ns.map(n => n.textContent)")


def y_ticks(pg) -> dict[str, float]:
    """tick label -> the y of its grid line."""
    return dict(
        pg.eval_on_selector_all(
            "#c text.y-tick",
            "ns => ns.map(n => [n.textContent, Number(n.getAttribute('y')) - 3.5])",
        )
    )


def test_loss_chart_is_one_chart_with_a_line_per_task_on_a_log_axis(blank):
    blank.evaluate(
        "s => Charts.lossChart(document.getElementById('c'), s, { marks: [{ x: 0.5, label: "
        "'stage 2' }] })",
        SPREAD,
    )
    blank.screenshot(path=str(ARTIFACTS / "chart-loss-log.png"))
    assert blank.get_attribute("#c svg", "data-scale") == "log"
    assert (
        blank.locator("#c svg").is_visible()
        and blank.locator("#c svg").bounding_box()["width"] > 500
    )
    assert texts(blank, "#c .y-label") == ["loss (log scale)"]
    assert texts(blank, "#c .x-label") == ["training progress"]
    ticks = y_ticks(blank)
    assert list(ticks) == ["0.001", "0.01", "0.1", "1", "10"]
    gaps = [b - a for a, b in zip(list(ticks.values()), list(ticks.values())[1:])]
    assert max(gaps) - min(gaps) < 0.01 and gaps[0] < 0  # decades evenly spaced, upwards
    assert texts(blank, "#c .x-tick") == ["0%", "25%", "50%", "75%", "100%"]
    assert texts(blank, "#c .legend-entry text") == list(SPREAD)
    for task, pts in SPREAD.items():
        line = blank.locator(f"#c polyline[data-task={task}]")
        assert line.count() == 1 and int(line.get_attribute("data-points")) == len(pts)
        assert line.is_visible()
        legend_colour = blank.get_attribute(f"#c .legend-entry[data-name={task}] line", "stroke")
        assert line.get_attribute("stroke") == legend_colour
    # a loss of 0.01 lies on the 0.01 grid line
    y = float(
        blank.get_attribute("#c polyline[data-task=identity]", "points").split()[1].split(",")[1]
    )
    assert abs(y - ticks["0.01"]) < 0.2
    assert "stage 2" in texts(blank, "#c .mark-label")


def test_loss_chart_is_linear_when_the_losses_are_alike(blank):
    blank.evaluate(
        "() => Charts.lossChart(document.getElementById('c'), { grasp: [[0, 0.7], [0.5, 0.6], "
        "[1, 0.52]] })"
    )
    assert blank.get_attribute("#c svg", "data-scale") == "linear"
    assert texts(blank, "#c .y-label") == ["loss"]
    assert list(y_ticks(blank)) == ["0", "0.2", "0.4", "0.6", "0.8"]


BARS = [
    {
        "label": "R@1",
        "values": {"ours": 0.4123456, "colour histogram": 0.3},
        "intervals": {"ours": [0.35, 0.47], "colour histogram": None},
    },
    {
        "label": "R@5",
        "values": {"ours": 0.62, "colour histogram": 0.999},
        "intervals": {"ours": [0.55, 0.7], "colour histogram": [0.98, 1.0]},
    },
]


def test_bars_carry_their_values_and_intervals(blank):
    blank.evaluate(
        "b => Charts.groupedBars(document.getElementById('c'), b, ['ours', 'colour histogram'],\n"
        "                          { percent: true, max: 1, ylabel: 'instance recall@k (%)', "
        "xlabel: 'k' })",
        BARS,
    )
    blank.screenshot(path=str(ARTIFACTS / "chart-bars.png"))
    assert texts(blank, "#c .y-label") == ["instance recall@k (%)"] and texts(
        blank, "#c .x-label"
    ) == ["k"]
    ticks = y_ticks(blank)
    assert list(ticks) == ["0%", "20%", "40%", "60%", "80%", "100%"]
    assert texts(blank, "#c .x-tick") == ["R@1", "R@5"]
    assert texts(blank, "#c .legend-entry text") == ["ours", "colour histogram"]
    zero, full = ticks["0%"], ticks["100%"]
    for group in BARS:
        for series, v in group["values"].items():
            sel = f"[data-series='{series}'][data-group='{group['label']}']"
            assert texts(blank, f"#c text.value{sel}") == [f"{round(v * 100)}"]  # 41, not 0.4123456
            bar_y = float(blank.get_attribute(f"#c rect.bar{sel}", "y"))
            assert abs(bar_y - (zero + (full - zero) * v)) < 0.1
            iv = group["intervals"][series]
            whisker = blank.locator(f"#c path.errorbar{sel}")
            if iv is None:
                assert whisker.count() == 0
                continue
            box = whisker.bounding_box()
            assert box and box["height"] > 1
            assert (
                float(whisker.get_attribute("data-low")) == iv[0]
                and float(whisker.get_attribute("data-high")) == iv[1]
            )
            label_y = float(blank.get_attribute(f"#c text.value{sel}", "y"))
            assert label_y < zero + (full - zero) * iv[1]  # the value above the whisker, not on it
    tip = blank.text_content("#c rect.bar[data-series='ours'][data-group='R@1'] title")
    assert tip == "ours R@1: 41.2% (95% interval 35.0% to 47.0%)"


@pytest.mark.parametrize(
    "expr,text",
    [
        ("Format.sig(0.123456789)", "0.123"),
        ("Format.sig(1234.56)", "1235"),
        ("Format.sig(1.5e-7)", "1.50e-7"),
        ("Format.sig(NaN)", "—"),
        ("Format.sig(null)", "—"),
        ("Format.tick(0.25)", "0.25"),
        ("Format.tick(1e-4)", "1e-4"),
        ("Format.tick(20)", "20"),
        ("Format.pct(0.41234)", "41.2%"),
        ("Format.length(0.0123456)", "12.3 mm"),
        (
            "Format.head('push_rmse', [0.0123456, 0.2, 0.003, 0.01, 1.5]).text",
            "x start 12.3 mm, y start 200 mm, x final 3.00 mm, y final 10.0 mm, z height 1.50 m",
        ),
        ("Format.head('poke_rmse', [0.123456789, 42.123]).text", "slope 0.123, intercept 42.1"),
        ("Format.head('grasp_auc', null).text", "—"),
        ("Format.head('grasp_auc', null).title.includes('same outcome')", True),
        ("Format.head('push_mse_std', 0.87654321).text", "0.877"),
        ("Format.head('grasp_balanced_accuracy', 0.6666666).text", "66.7%"),
    ],
)
def test_figures_are_formatted_for_a_person(blank, expr, text):
    assert blank.evaluate(expr) == text
