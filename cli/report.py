"""The demo's HTML report: its plots, drawn as SVG here (the project has no plotting library, and a
report of a few hundred elements needs none), and its figures written for a person.

Every plot says what it shows: axis labels, ticks with values, a legend, and on bars the value and
its 95% interval. Losses of different tasks span orders of magnitude, so their axis turns
logarithmic when the largest loss is ten times the smallest or more. A figure that is missing is
"—" with a title that says why, never "None" or "nan"."""

import base64
import html
import json
import math
from pathlib import Path

from curiosity.cli.polling import sse_events

MISSING = "—"
METHODS = (
    ("ours", "ours (trained)"),
    ("random_init", "random-init root"),
    ("colour_histogram", "colour histogram"),
    ("thumbnail", "8x8 thumbnail"),
)
FIGURES = (
    ("instance", "recall@1", "inst R@1"),
    ("instance", "recall@5", "inst R@5"),
    ("instance", "mAP", "inst mAP"),
    ("category", "recall@1", "cat R@1"),
    ("category", "mAP", "cat mAP"),
)
KS = (1, 5, 10, 20)
COLOURS = ("#2563eb", "#ea580c", "#16a34a", "#9333ea", "#dc2626", "#0891b2", "#ca8a04", "#4b5563")
TASK_ORDER = ("grasp", "push", "poke", "identity", "autoencoder")
LOG_RATIO = 10  # a loss axis turns logarithmic when max / min reaches this
PUSH_PARTS = ("x start", "y start", "x final", "y final", "z height")
POKE_PARTS = ("slope", "intercept")


# --- numbers --------------------------------------------------------------------------------------


def finite(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def sig(value, digits: int = 3) -> str:
    """`value` to `digits` significant figures: 0.123456789 -> 0.123, 1234.56 ->
    1235, 1.5e-7 -> 1.50e-7."""
    if not finite(value):
        return MISSING
    if value == 0:
        return "0"
    exponent = math.floor(math.log10(abs(value)))
    if exponent < -3 or exponent >= 6:
        mantissa, power = f"{value:.{digits - 1}e}".split("e")
        return f"{mantissa}e{int(power)}"
    return f"{value:.{max(0, digits - 1 - exponent)}f}"


def tick(value) -> str:
    """A tick label: significant figures without trailing zeros (0.5, 2, 1e-4)."""
    text = sig(value, 3)
    if "e" in text:
        mantissa, power = text.split("e")
        mantissa = mantissa.rstrip("0").rstrip(".")
        return f"{mantissa}e{power}"
    return text.rstrip("0").rstrip(".") if "." in text else text


def percent(value, decimals: int = 1) -> str:
    return MISSING if not finite(value) else f"{100 * value:.{decimals}f}%"


def length(metres) -> str:
    """A length with its unit: millimetres below a metre, three significant figures."""
    if not finite(metres):
        return MISSING
    return f"{sig(metres * 1000)} mm" if abs(metres) < 1 else f"{sig(metres)} m"


# why a figure can be missing, said where it is missing
WHY = {
    "linear_probe_accuracy": (
        "no linear probe: it needs two or more categories with two or more held-out objects each"
    ),
    "grasp_balanced_accuracy": (
        "every validation grasp had the same outcome: balanced accuracy "
        "needs successes and failures"
    ),
    "grasp_auc": "every validation grasp had the same outcome: AUC needs successes and failures",
}


NAMES = {
    "grasp_n": "validation grasps",
    "grasp_success_rate": "grasps that succeeded",
    "grasp_accuracy": "grasp accuracy (p > 0.5)",
    "grasp_majority_baseline": "majority-class accuracy",
    "grasp_balanced_accuracy": "grasp balanced accuracy",
    "grasp_auc": "grasp AUC",
    "push_mse_std": "push MSE (standardised)",
    "push_rmse": "push RMSE",
    "poke_mse_std": "poke MSE (standardised)",
    "poke_rmse": "poke line RMSE",
    "poke_log_slope_rmse": "poke log-slope RMSE",
}


def why_missing(key: str) -> str:
    return WHY.get(key, f"{key.replace('_', ' ')}: not computed for this model")


def head_figure(key: str, value) -> tuple[str, str]:
    """(text, title) of one validation-head figure, with its unit."""
    if value is None or (not isinstance(value, list) and not finite(value)):
        return MISSING, why_missing(key)
    if key == "push_rmse":
        return (
            ", ".join(f"{part} {length(v)}" for part, v in zip(PUSH_PARTS, value)),
            "root-mean-square error of the predicted push, per coordinate (robot frame)",
        )
    if key == "poke_rmse":
        return (
            ", ".join(f"{part} {sig(v)}" for part, v in zip(POKE_PARTS, value)),
            "root-mean-square error of the fitted poke line, in the poke readings' own units",
        )
    if key.endswith("_mse_std"):
        return sig(
            value
        ), "mean squared error on standardised targets: 1 is what predicting the mean scores"
    if key in (
        "grasp_accuracy",
        "grasp_balanced_accuracy",
        "grasp_majority_baseline",
        "grasp_success_rate",
    ):
        return percent(value), ""
    if key == "grasp_n" or isinstance(value, int):
        return str(value), ""
    if isinstance(value, list):
        return ", ".join(sig(v) for v in value), ""
    return sig(value), ""


def with_interval(m: dict, level: str, metric: str) -> str:
    value = (m.get(level) or {}).get(metric)
    if not finite(value):
        return MISSING
    interval = (m.get("intervals", {}).get(level) or {}).get(metric)
    if not interval or not all(finite(x) for x in interval):
        return f"{value:.3f}"
    return f"{value:.3f} [{interval[0]:.3f}, {interval[1]:.3f}]"


# --- axes -----------------------------------------------------------------------------------------


def provenance_lines(model: dict) -> list[str]:
    """What a model (GET /models/{id}) is a function of, and whether others of its recipe agree."""
    p = model.get("provenance")
    if not p:
        return ["provenance: not recorded (a model stored before provenance was)"]
    lines = [
        f"provenance: dataset {p['dataset_fingerprint'][:16]} ({p['records']} records), seed "
        f"{p['seed']}, {p['threads']} thread{'s' if p['threads'] != 1 else ''}, "
        f"{p['workers']} rank{'s' if p['workers'] != 1 else ''}, code {p['code_version']}, torch "
        f"{p['torch']}, onnxruntime {p['onnxruntime']}, cpu {p['cpu']}; weights "
        f"{p['weights_sha256'][:16]}"
    ]
    check = model.get("reproducibility")
    if check:
        lines.append(
            {
                "unique": "reproducibility: no other model of this recipe",
                "reproduced": (
                    "reproducibility: the same weights as "
                    f"{', '.join(check['same_weights'])}, of the same recipe"
                ),
                "differs": f"NOT REPRODUCIBLE: {', '.join(check['other_weights'])}, of the same "
                "recipe (dataset, config, seed, threads, code and libraries), have other "
                "weights: a bug",
            }[check["status"]]
        )
    return lines


def _clean(x: float) -> float:
    return float(f"{x:.12g}")  # 0.30000000000000004 -> 0.3


def nice_step(span: float, count: int) -> float:
    raw = span / max(1, count)
    power = 10 ** math.floor(math.log10(raw))
    return next(m * power for m in (1, 2, 2.5, 5, 10) if m * power >= raw)


def linear_ticks(lo: float, hi: float, count: int = 5) -> list[float]:
    """Round ticks covering [lo, hi]: the first at or below lo, the last at or above hi."""
    if hi - lo <= 0:
        hi = lo + (abs(lo) or 1.0)
    step = nice_step(hi - lo, count)
    first, last = math.floor(lo / step + 1e-9), math.ceil(hi / step - 1e-9)
    return [_clean(k * step) for k in range(first, last + 1)]


def log_ticks(lo: float, hi: float) -> list[float]:
    """Decades covering [lo, hi], with 2 and 5 between them when there are two decades or fewer."""
    first, last = math.floor(math.log10(lo)), math.ceil(math.log10(hi))
    if last == first:
        last += 1
    steps = (1, 2, 5) if last - first <= 2 else (1,)
    ticks = [_clean(m * 10.0**e) for e in range(first, last) for m in steps]
    return ticks + [_clean(10.0**last)]


class Axis:
    """A value axis onto pixels [p0, p1] (p0 at the first tick), linear or logarithmic."""

    def __init__(
        self,
        values: list[float],
        p0: float,
        p1: float,
        *,
        log: bool | None = None,
        zero: bool = True,
        ticks: list[float] | None = None,
    ):
        positive = [v for v in values if finite(v) and v > 0]
        values = [v for v in values if finite(v)] or [0.0, 1.0]
        if log is None:
            log = len(positive) == len(values) and max(values) / min(values) >= LOG_RATIO
        self.log = log
        if ticks is None:
            lo, hi = min(values), max(values)
            ticks = log_ticks(lo, hi) if log else linear_ticks(min(lo, 0.0) if zero else lo, hi)
        self.ticks, self.p0, self.p1 = ticks, p0, p1
        self.lo, self.hi = ticks[0], ticks[-1]

    def _t(self, v: float) -> float:
        return math.log10(v) if self.log else v

    def __call__(self, v: float) -> float:
        return self.p0 + (self.p1 - self.p0) * (self._t(v) - self._t(self.lo)) / (
            self._t(self.hi) - self._t(self.lo)
        )


# --- SVG ------------------------------------------------------------------------------------------


def el(tag: str, attrs: dict, text: str | None = None, children: str = "") -> str:
    a = "".join(
        f' {k.replace("_", "-")}="{html.escape(str(v), quote=True)}"'
        for k, v in attrs.items()
        if v is not None
    )
    inner = (html.escape(text) if text is not None else "") + children
    return f"<{tag}{a}>{inner}</{tag}>"


STYLE = (
    "<style>text{font-family:sans-serif}.tick{font-size:11px;fill:#4b5563}"
    ".axis-label{font-size:12px;fill:#1f2937}"
    ".legend{font-size:12px;fill:#1f2937}.value{font-size:10px;fill:#1f2937}.grid{stroke:#e5e7eb}"
    ".frame{stroke:#6b7280;fill:none}.mark{stroke:#9ca3af;stroke-dasharray:4 3}"
    ".errorbar{stroke:#111827}.title{font-size:13px;font-weight:600;fill:#1f2937}</style>"
)


def _svg(width: int, height: int, label: str, body: list[str]) -> str:
    return el(
        "svg",
        {
            "xmlns": "http://www.w3.org/2000/svg",
            "width": width,
            "height": height,
            "viewBox": f"0 0 {width} {height}",
            "role": "img",
            "aria-label": label,
        },
        children=STYLE + "".join(body),
    )


def _y_axis(ax: Axis, left: float, right: float, label: str, fmt=tick) -> list[str]:
    out = []
    for v in ax.ticks:
        y = ax(v)
        out.append(
            el(
                "line",
                {"class": "grid", "x1": left, "x2": right, "y1": f"{y:.1f}", "y2": f"{y:.1f}"},
            )
        )
        out.append(
            el(
                "text",
                {
                    "class": "tick",
                    "x": left - 6,
                    "y": f"{y + 4:.1f}",
                    "text-anchor": "end",
                    "data-value": repr(v),
                },
                fmt(v),
            )
        )
    mid = (ax.p0 + ax.p1) / 2
    out.append(
        el(
            "text",
            {
                "class": "axis-label",
                "x": 14,
                "y": f"{mid:.1f}",
                "text-anchor": "middle",
                "transform": f"rotate(-90 14 {mid:.1f})",
            },
            label,
        )
    )
    return out


def _legend(names: list[str], x: float, y: float, line: bool) -> list[str]:
    out = []
    for i, name in enumerate(names):
        colour = COLOURS[i % len(COLOURS)]
        swatch = (
            el(
                "line",
                {
                    "x1": x,
                    "x2": x + 18,
                    "y1": y - 4,
                    "y2": y - 4,
                    "stroke": colour,
                    "stroke-width": 3,
                },
            )
            if line
            else el("rect", {"x": x, "y": y - 10, "width": 12, "height": 12, "fill": colour})
        )
        out.append(
            el(
                "g",
                {"class": "legend-entry", "data-name": name},
                children=swatch
                + el("text", {"class": "legend", "x": x + (22 if line else 16), "y": y}, name),
            )
        )
        x += (30 if line else 24) + 7 * len(name)
    return out


def loss_series(events: str) -> tuple[dict[str, list[tuple[float, float]]], float | None]:
    """A job's server-sent events -> ({task: [(progress, loss), ...]}, where stage 2 began)."""
    series: dict[str, list[tuple[float, float]]] = {}
    stage2 = None
    for _, type_, point in sse_events(events.splitlines()):  # splitlines: SSE lines may end in CRLF
        if type_ != "progress":
            continue
        if point.get("stage") == 2 and stage2 is None:
            stage2 = point["progress"]
        for task, value in point["losses"].items():
            pts = series.setdefault(task, [])
            while pts and pts[-1][0] >= point["progress"]:  # a resumed attempt redoes steps
                pts.pop()
            pts.append((point["progress"], value))
    order = {t: i for i, t in enumerate(TASK_ORDER)}
    return dict(
        sorted(series.items(), key=lambda kv: (order.get(kv[0], len(order)), kv[0]))
    ), stage2


def loss_svg(series: dict[str, list[tuple[float, float]]], stage2: float | None = None) -> str:
    """One line per task over training progress; the loss axis logarithmic when
    losses span a decade."""
    if not any(series.values()):
        return "<p>No loss was reported.</p>"
    W, H, L, R, T, B = 720, 320, 72, 20, 44, 50
    losses = [v for pts in series.values() for _, v in pts if finite(v)]
    if not losses:
        return "<p>No finite loss was reported.</p>"
    ys = Axis(losses, H - B, T)
    xs = Axis([0.0, 1.0], L, W - R, log=False, ticks=[0.0, 0.25, 0.5, 0.75, 1.0])
    body = _y_axis(ys, L, W - R, "loss (log scale)" if ys.log else "loss")
    for v in xs.ticks:
        body.append(
            el(
                "text",
                {
                    "class": "tick",
                    "x": f"{xs(v):.1f}",
                    "y": H - B + 16,
                    "text-anchor": "middle",
                    "data-value": repr(v),
                },
                f"{100 * v:.0f}%",
            )
        )
    body.append(
        el(
            "text",
            {"class": "axis-label", "x": (L + W - R) / 2, "y": H - 10, "text-anchor": "middle"},
            "training progress (share of all iterations, stage 1 then stage 2)",
        )
    )
    body.append(
        el("rect", {"class": "frame", "x": L, "y": T, "width": W - L - R, "height": H - T - B})
    )
    if stage2 is not None:
        x = xs(stage2)
        body.append(
            el("line", {"class": "mark", "x1": f"{x:.1f}", "x2": f"{x:.1f}", "y1": T, "y2": H - B})
        )
        body.append(
            el("text", {"class": "tick", "x": f"{x + 4:.1f}", "y": T + 14}, "stage 2 starts")
        )
    for i, (task, pts) in enumerate(series.items()):
        colour = COLOURS[i % len(COLOURS)]
        kept = [(x, v) for x, v in pts if finite(v) and (v > 0 or not ys.log)]
        points = " ".join(f"{xs(x):.1f},{ys(v):.1f}" for x, v in kept)
        last = f"{task}: last loss {sig(kept[-1][1])}" if kept else task
        body.append(
            el(
                "polyline",
                {
                    "class": "loss",
                    "data-task": task,
                    "fill": "none",
                    "stroke": colour,
                    "stroke-width": 2,
                    "points": points,
                },
                children=el("title", {}, last),
            )
        )
    body += _legend(list(series), L, 24, line=True)
    return _svg(W, H, "training loss per task", body)


def recall_svg(metrics: dict, level: str) -> str:
    """recall@k of every method as grouped bars, each with its value and its 95% interval."""
    methods = [
        (key, name)
        for key, name in METHODS
        if isinstance(metrics.get(key), dict) and level in metrics[key]
    ]
    if not methods:
        return "<p>No evaluation on held-out objects.</p>"
    W, H, L, R, T, B = 720, 320, 72, 20, 44, 50
    ys = Axis([0.0, 1.0], H - B, T, log=False, ticks=[0.0, 0.2, 0.4, 0.6, 0.8, 1.0])
    body = _y_axis(ys, L, W - R, f"{level} recall@k (%)", fmt=lambda v: f"{100 * v:.0f}%")
    group_w = (W - L - R) / len(KS)
    bar_w = min(30.0, group_w * 0.8 / len(methods))
    for gi, k in enumerate(KS):
        metric = f"recall@{k}"
        x0 = L + gi * group_w + (group_w - bar_w * len(methods)) / 2
        for si, (key, name) in enumerate(methods):
            value = metrics[key][level].get(metric)
            if not finite(value):
                continue
            x, top = x0 + si * bar_w, ys(value)
            interval = (metrics[key].get("intervals", {}).get(level) or {}).get(metric) or []
            has_interval = bool(interval) and all(finite(v) for v in interval)
            tip = f"{name} R@{k}: {percent(value)}" + (
                f" (95% interval {percent(interval[0])} to {percent(interval[1])})"
                if has_interval
                else ""
            )
            parts = [
                el(
                    "rect",
                    {
                        "class": "bar",
                        "x": f"{x + 1:.1f}",
                        "y": f"{top:.1f}",
                        "width": f"{bar_w - 2:.1f}",
                        "height": f"{ys(0.0) - top:.1f}",
                        "fill": COLOURS[si % len(COLOURS)],
                    },
                    children=el("title", {}, tip),
                )
            ]
            label_y = top
            if has_interval:
                cx, lo, hi = x + bar_w / 2, ys(interval[0]), ys(interval[1])
                parts.append(
                    el(
                        "path",
                        {
                            "class": "errorbar",
                            "data-low": repr(interval[0]),
                            "data-high": repr(interval[1]),
                            "d": f"M{cx - 4:.1f},{lo:.1f}H{cx + 4:.1f}M{cx:.1f},{lo:.1f}V{hi:.1f}"
                            f"M{cx - 4:.1f},{hi:.1f}H{cx + 4:.1f}",
                        },
                    )
                )
                label_y = min(top, hi)
            parts.append(
                el(
                    "text",
                    {
                        "class": "value",
                        "x": f"{x + bar_w / 2:.1f}",
                        "y": f"{label_y - 4:.1f}",
                        "text-anchor": "middle",
                    },
                    f"{100 * value:.0f}",
                )
            )
            body.append(el("g", {"data-method": key, "data-k": k}, children="".join(parts)))
        body.append(
            el(
                "text",
                {
                    "class": "tick",
                    "x": f"{L + (gi + 0.5) * group_w:.1f}",
                    "y": H - B + 16,
                    "text-anchor": "middle",
                },
                f"R@{k}",
            )
        )
    body.append(
        el(
            "text",
            {"class": "axis-label", "x": (L + W - R) / 2, "y": H - 10, "text-anchor": "middle"},
            "k: a query counts when one of its k nearest images is a positive (bars: value in %, "
            "whiskers: 95% interval)",
        )
    )
    body.append(el("line", {"class": "frame", "x1": L, "x2": W - R, "y1": ys(0.0), "y2": ys(0.0)}))
    body += _legend([name for _, name in methods], L, 24, line=False)
    return _svg(W, H, f"{level} recall@k against the baselines", body)


# --- the page -------------------------------------------------------------------------------------


def _img(data: bytes, width: int | None = 112, alt: str = "") -> str:
    size = f' width="{width}"' if width else ""
    return (
        f'<img{size} alt="{html.escape(alt)}" '
        f'src="data:image/png;base64,{base64.b64encode(data).decode()}">'
    )


def _cell(text: str, title: str = "") -> str:
    return (
        f'<td title="{html.escape(title)}">{html.escape(text)}</td>'
        if title
        else f"<td>{html.escape(text)}</td>"
    )


def heads_table(metrics: dict) -> str:
    heads = metrics.get("validation_heads") or {}
    if not heads:
        return "<p>No validation figures for the heads.</p>"
    rows = "".join(
        f"<tr><th>{html.escape(NAMES.get(key, key.replace('_', ' ')))}</th>"
        f"{_cell(*head_figure(key, value))}</tr>"
        for key, value in heads.items()
    )
    return f'<table class="heads">{rows}</table>'


def write_report(
    path: Path,
    stats,
    job,
    model,
    result,
    events: str,
    timings,
    *,
    verdicts: list[str],
    grasp: str | None,
) -> Path:
    metrics = model["metrics"]
    rows = "".join(
        f"<tr><td>{label}</td>"
        + "".join(_cell(with_interval(metrics[key], lv, mt)) for lv, mt, _ in FIGURES)
        + (
            _cell(sig(metrics[key].get("linear_probe_accuracy")))
            if finite(metrics[key].get("linear_probe_accuracy"))
            else _cell(MISSING, why_missing("linear_probe_accuracy"))
        )
        + "</tr>"
        for key, label in METHODS
        if key in metrics
    )
    ours = metrics.get("ours", {})
    verdict_items = "".join(f"<li>{html.escape(line)}</li>" for line in verdicts)
    grid = "".join(
        f"<figure>{_img(result['thumbs'][n['sha256']])}"
        f"<figcaption>{html.escape(str(n['object_id']))}<br>"
        f"{n['score']:.3f}</figcaption></figure>"
        for n in result["neighbors"]
    )
    best = result["graspmap"]["best"]
    same_object = sum(n["object_id"] == result["query"]["object_id"] for n in result["neighbors"])
    series, stage2 = loss_series(events)
    timing_rows = "".join(f"<tr><td>{html.escape(n)}</td><td>{s:.1f}</td></tr>" for n, s in timings)
    page = f"""<!doctype html><html><head><meta charset="utf-8"><title>Curiosity demo report</title>
<style>body{{font-family:sans-serif;max-width:980px;margin:2em auto}}table{{border-collapse:collapse}}
td,th{{border:1px solid #ccc;padding:4px 8px;text-align:right}}figure{{display:inline-block;margin:4px;text-align:center}}</style>
</head><body><h1>Curiosity demo</h1>
<p>Records stored: {html.escape(json.dumps(stats["counts"]))}; training snapshot {html.escape(json.dumps(job["snapshot"].get("counts", {})))}.
Model <code>{model["id"]}</code> (preset {model["preset"]}).</p>
<h2>Training losses</h2>
{loss_svg(series, stage2)}
<h2>Held-out objects: recall@k against the baselines</h2>
<p>{ours.get("n_objects", MISSING)} held-out objects, {ours.get("n_queries", MISSING)} queries (every view against all other images);
[low, high] = 95% interval resampling whole objects. The random-init root is the mean of several inits.</p>
<table><tr><th>method</th>{"".join(f"<th>{f[2]}</th>" for f in FIGURES)}<th>linear probe</th></tr>{rows}</table>
<h3>Does it beat the baselines? (paired differences on the same images)</h3><ul>{verdict_items}</ul>
<p>{html.escape(grasp or "no validation grasps")}</p>
{recall_svg(metrics, "instance")}
{recall_svg(metrics, "category")}
<h3>Heads on validation objects</h3>{heads_table(metrics)}
<h2>Retrieval</h2><p>Query: the held-out view of lowest record id (object {html.escape(str(result["query"]["object_id"]))}),
so two runs show the same one:</p>{_img(result["query_image"], 160)}
<p>Nearest stored images (object, cosine): {same_object} of these {len(result["neighbors"])} are the query's object; over
every held-out query the model's R@1 is {percent(ours.get("instance", {}).get("recall@1"))} (how often a query's nearest image
is its own object), so one query's neighbours vary around that.</p>{grid}
<h2>Grasp map</h2><p>Best grasp u = {best["u"]:.0f} px, v = {best["v"]:.0f} px, θ = {best["theta_deg"]:.0f}°, p = {best["p"]:.2f}.
Colour: the probability that a grasp at the best angle succeeds there (the colour bar's scale, 0 to 1);
hatched grey: the margin the map does not cover (a grasp centred there would need pixels outside the image).</p>
{_img(result["overlay"], None, "grasp map overlay")}
<h2>Wall time</h2><table>{timing_rows}</table></body></html>"""
    path.write_text(page)
    return path
