"""The demo report's plots and figures, read back from the SVG and HTML they render: what a person
needs to read them (axis labels, ticks with values, a legend, bar values and intervals) is there,
and where the data says it should be."""

import re
import xml.etree.ElementTree as ET

import cv2
import numpy as np
import pytest

from curiosity.cli import report

NS = {"s": "http://www.w3.org/2000/svg"}


def parse(svg: str) -> ET.Element:
    return ET.fromstring(svg)


def texts(root: ET.Element, cls: str) -> list[str]:
    return [t.text for t in root.iterfind(".//s:text", NS) if cls in t.get("class", "").split()]


def y_ticks(root: ET.Element) -> dict[str, float]:
    """tick label -> its y (the label's baseline sits 4 px under its grid line)."""
    return {
        t.text: float(t.get("y")) - 4
        for t in root.iterfind(".//s:text", NS)
        if t.get("class") == "tick" and t.get("text-anchor") == "end"
    }


def points(line: ET.Element) -> list[tuple[float, float]]:
    return [tuple(map(float, p.split(","))) for p in line.get("points").split()]


# --- numbers --------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "value,text",
    [
        (0.123456789, "0.123"),
        (1234.56, "1235"),
        (1.5e-7, "1.50e-7"),
        (0.0999, "0.0999"),
        (0, "0"),
        (-2.5, "-2.50"),
        (float("nan"), "—"),
        (None, "—"),
        (float("inf"), "—"),
        (123456789.0, "1.23e8"),
    ],
)
def test_significant_figures(value, text):
    assert report.sig(value) == text


@pytest.mark.parametrize(
    "value,text",
    [
        (0.25, "0.25"),
        (1e-4, "1e-4"),
        (20.0, "20"),
        (0.001, "0.001"),
        (1.0, "1"),
        (0.5, "0.5"),
        (100000.0, "100000"),
    ],
)
def test_tick_labels_drop_trailing_zeros(value, text):
    assert report.tick(value) == text


def test_head_figures_have_units_and_missing_ones_say_why():
    text, title = report.head_figure("push_rmse", [0.0123456, 0.0456, 0.2, 0.003, 1.5])
    assert (
        text == "x start 12.3 mm, y start 45.6 mm, x final 200 mm, y final 3.00 mm, z height 1.50 m"
    )
    assert "robot frame" in title
    text, title = report.head_figure("poke_rmse", [0.123456789, 42.123456])
    assert text == "slope 0.123, intercept 42.1" and "units" in title
    assert report.head_figure("grasp_balanced_accuracy", 0.6666666) == ("66.7%", "")
    assert report.head_figure("grasp_n", 12) == ("12", "")
    assert report.head_figure("push_mse_std", 0.987654321)[0] == "0.988"
    for key in ("grasp_auc", "grasp_balanced_accuracy"):
        text, title = report.head_figure(key, None)
        assert text == "—" and "same outcome" in title
    assert report.head_figure("something_new", float("nan"))[0] == "—"


def test_ticks_cover_the_data_with_round_values():
    assert report.linear_ticks(0, 0.73) == [0.0, 0.2, 0.4, 0.6, 0.8]
    assert report.log_ticks(0.004, 2.0) == [0.001, 0.01, 0.1, 1.0, 10.0]
    assert report.log_ticks(0.011, 0.9) == [
        0.01,
        0.02,
        0.05,
        0.1,
        0.2,
        0.5,
        1.0,
    ]  # two decades: 2 and 5 between


# --- loss curves ----------------------------------------------------------------------------------

SPREAD = {
    "grasp": [(0.1, 0.69), (0.3, 0.2), (0.6, 0.05)],
    "push": [(0.5, 2.0), (1.0, 0.5)],
    "identity": [(0.5, 0.3), (0.75, 0.01), (1.0, 0.004)],
}


def test_loss_plot_is_logarithmic_when_losses_span_decades():
    root = parse(report.loss_svg(SPREAD, stage2=0.5))
    assert texts(root, "axis-label")[0] == "loss (log scale)"
    assert any(t.startswith("training progress") for t in texts(root, "axis-label"))
    ticks = y_ticks(root)
    assert list(ticks) == ["0.001", "0.01", "0.1", "1", "10"]
    assert [t for t in texts(root, "tick") if t.endswith("%")] == [
        "0%",
        "25%",
        "50%",
        "75%",
        "100%",
    ]
    # decades are evenly spaced, and a loss of 0.01 sits on the 0.01 grid line
    gaps = np.diff(list(ticks.values()))
    assert np.allclose(gaps, gaps[0]) and gaps[0] < 0
    identity = root.find(".//s:polyline[@data-task='identity']", NS)
    assert points(identity)[1][1] == pytest.approx(ticks["0.01"], abs=0.2)
    # one line per task, each in the legend, each with all its points
    assert [g.get("data-name") for g in root.iterfind(".//s:g[@class='legend-entry']", NS)] == list(
        SPREAD
    )
    for task, pts in SPREAD.items():
        line = root.find(f".//s:polyline[@data-task='{task}']", NS)
        assert len(points(line)) == len(pts)
        legend_colour = root.find(f".//s:g[@data-name='{task}']/s:line", NS).get("stroke")
        assert line.get("stroke") == legend_colour
    assert "stage 2 starts" in texts(root, "tick")


def test_loss_plot_is_linear_when_losses_are_alike():
    root = parse(report.loss_svg({"grasp": [(0.0, 0.7), (0.5, 0.6), (1.0, 0.52)]}))
    assert texts(root, "axis-label")[0] == "loss"
    ticks = y_ticks(root)
    assert list(ticks) == ["0", "0.2", "0.4", "0.6", "0.8"]
    gaps = np.diff(list(ticks.values()))
    assert np.allclose(gaps, gaps[0])
    (x, y), *_ = points(root.find(".//s:polyline", NS))
    lo, hi = ticks["0.6"], ticks["0.8"]
    assert y == pytest.approx(lo + (hi - lo) * 0.5, abs=0.2)  # 0.7: half way from 0.6 to 0.8


def test_loss_series_are_read_from_the_job_events():
    def event(stage, progress, losses):
        return (
            f'event: progress\r\ndata: {{"stage": {stage}, "progress": {progress}, "losses": '
            f"{losses}}}\r\n\r\n"
        )

    events = (
        event(1, 0.1, '{"grasp": 0.7}')
        + event(1, 0.2, '{"grasp": 0.6}')
        + "event: log\ndata: {}\n\n"
        + event(1, 0.2, '{"grasp": 0.65}')  # a resumed attempt redoes a step
        + event(2, 0.6, '{"identity": 0.3, "grasp": 0.5, "push": 1.1}')
    )
    series, stage2 = report.loss_series(events)
    assert list(series) == ["grasp", "push", "identity"]  # the task order of the paper
    assert series["grasp"] == [(0.1, 0.7), (0.2, 0.65), (0.6, 0.5)] and stage2 == 0.6


# --- recall bars ----------------------------------------------------------------------------------


def method(values: dict, half: float | None = 0.05) -> dict:
    m = {"instance": values, "category": {k: v / 2 for k, v in values.items()}, "intervals": {}}
    if half is not None:
        m["intervals"] = {
            level: {k: [max(0, v - half), min(1, v + half)] for k, v in m[level].items()}
            for level in ("instance", "category")
        }
    return m


METRICS = {
    "ours": method({"recall@1": 0.4123456, "recall@5": 0.62, "recall@10": 0.71, "recall@20": 0.8}),
    "random_init": method({"recall@1": 0.2, "recall@5": 0.41, "recall@10": 0.5, "recall@20": 0.6}),
    "colour_histogram": method(
        {"recall@1": 0.3, "recall@5": 0.5, "recall@10": 0.55, "recall@20": 0.66}
    ),
    "thumbnail": method(
        {"recall@1": 0.1, "recall@5": 0.2, "recall@10": 0.3, "recall@20": 0.999}, half=None
    ),
}


def test_recall_bars_print_their_values_and_intervals():
    root = parse(report.recall_svg(METRICS, "instance"))
    assert texts(root, "axis-label")[0] == "instance recall@k (%)"
    assert list(y_ticks(root)) == ["0%", "20%", "40%", "60%", "80%", "100%"]
    assert [t for t in texts(root, "tick") if t.startswith("R@")] == ["R@1", "R@5", "R@10", "R@20"]
    labels = dict(report.METHODS)
    assert [g.get("data-name") for g in root.iterfind(".//s:g[@class='legend-entry']", NS)] == [
        labels[m] for m in METRICS
    ]
    ticks = y_ticks(root)
    zero, full = ticks["0%"], ticks["100%"]
    to_y = lambda v: zero + (full - zero) * v  # noqa: E731
    for key, m in METRICS.items():
        for k in report.KS:
            g = root.find(f".//s:g[@data-method='{key}'][@data-k='{k}']", NS)
            value = m["instance"][f"recall@{k}"]
            assert g.find("s:text", NS).text == f"{100 * value:.0f}"  # 41, not 0.4123456
            bar = g.find("s:rect", NS)
            assert float(bar.get("y")) == pytest.approx(to_y(value), abs=0.1)
            assert "%" in bar.find("s:title", NS).text
            err = g.find("s:path[@class='errorbar']", NS)
            if key == "thumbnail":
                assert err is None  # no interval, no whisker, still a value
                continue
            lo, hi = m["intervals"]["instance"][f"recall@{k}"]
            ys = [
                float(a or b) for a, b in re.findall(r"M[-\d.]+,([-\d.]+)|V([-\d.]+)", err.get("d"))
            ]
            assert len(ys) == 4
            assert min(ys) == pytest.approx(to_y(hi), abs=0.1) and max(ys) == pytest.approx(
                to_y(lo), abs=0.1
            )
            # the value sits above the whisker, never on it
            assert float(g.find("s:text", NS).get("y")) < to_y(hi)


def test_a_bar_at_100_percent_keeps_its_label_inside_the_chart_and_clear_of_the_legend():
    full = {
        "ours": method(
            {"recall@1": 1.0, "recall@5": 1.0, "recall@10": 1.0, "recall@20": 1.0}, half=0.0
        )
    }
    root = parse(report.recall_svg(full, "instance"))
    legend_bottom = max(
        float(t.get("y")) for t in root.iterfind(".//s:g[@class='legend-entry']/s:text", NS)
    )
    for g in root.iterfind(".//s:g[@data-method='ours']", NS):
        label = g.find("s:text", NS)
        assert label.text == "100" and legend_bottom + 8 <= float(label.get("y")) < float(
            g.find("s:rect", NS).get("y")
        )


def test_a_method_without_a_level_is_left_out_and_nothing_says_none():
    metrics = {"ours": METRICS["ours"], "random_init": {"n_runs": 3}}
    svg = report.recall_svg(metrics, "category")
    root = parse(svg)
    assert [g.get("data-name") for g in root.iterfind(".//s:g[@class='legend-entry']", NS)] == [
        "ours (trained)"
    ]
    assert "None" not in svg and "nan" not in svg.lower()
    assert "<svg" not in report.recall_svg({}, "instance")


# --- the page -------------------------------------------------------------------------------------


def test_the_report_shows_every_plot_and_no_raw_float(tmp_path):
    png = cv2.imencode(".png", np.zeros((8, 8, 3), np.uint8))[1].tobytes()
    metrics = {
        k: dict(v, linear_probe_accuracy=None if k == "ours" else 0.123456789)
        for k, v in METRICS.items()
    }
    metrics["validation_heads"] = {
        "push_rmse": [0.0123456789] * 5,
        "push_mse_std": 0.87654321,
        "grasp_auc": None,
    }
    model = {"id": "m1", "preset": "cpu", "metrics": metrics}
    result = {
        "thumbs": {"a": png},
        "neighbors": [{"sha256": "a", "object_id": "o1", "score": 0.987654321}],
        "graspmap": {"best": {"u": 53.3333333, "v": 71.0, "theta_deg": 30.0, "p": 0.7777777}},
        "query": {"object_id": "o1"},
        "query_image": png,
        "overlay": png,
    }
    events = 'event: progress\ndata: {"stage": 1, "progress": 0.5, "losses": {"grasp": 0.69}}\n\n'
    path = report.write_report(
        tmp_path / "r.html",
        {"counts": {"grasp": 1}},
        {"snapshot": {}},
        model,
        result,
        events,
        [("train", 12.3456)],
        verdicts=["ours BEATS x"],
        grasp=None,
    )
    page = path.read_text()
    assert page.count("<svg") == 3  # losses, instance and category recall
    assert "0.123456789" not in page and "0.0123456789" not in page and "None" not in page
    assert "x start 12.3 mm" in page and "0.877" in page
    # missing figures are a dash with the reason as the cell's title
    assert re.search(r'<td title="no linear probe[^"]*">—</td>', page)
    assert re.search(r'<td title="every validation grasp had the same outcome[^"]*">—</td>', page)
    assert "u = 53 px" in page and "not cover" in page
    assert "<td>12.3</td>" in page  # the wall time of a step
