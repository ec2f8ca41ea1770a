"""A model's paired comparisons with the baselines as its readers get them (the API, the CLI, the
demo and its report): each figure's verdict, or "not computed" and why where no paired interval
exists, and the verdicts in words, naming every figure that loses.

The evaluation stores a difference that has nothing to measure as null (JSON has no NaN), and an
interval of null bounds is neither above nor below 0. Read as it is stored, that is "inside the
noise", a claim about a figure that was never measured; so a comparison without finite bounds, or
over fewer than MIN_OBJECTS objects that both methods scored (a bootstrap of one object is an
interval of width 0), is "not computed" here, with the reason in words."""

import copy
import math

HEADLINE = (
    ("instance", "recall@1"),
    ("instance", "mAP"),
    ("category", "mAP"),
)  # said for every baseline
LEVELS = ("instance", "category")
NOT_COMPUTED = "not computed"
MIN_OBJECTS = 2
LABELS = {
    "random_init": "the random-init root",
    "colour_histogram": "a colour histogram",
    "thumbnail": "an 8x8 thumbnail",
}


def finite(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def _scored_by_both(metrics: dict, baseline: str, level: str, metric: str) -> int | None:
    """How many held-out objects both methods scored on this figure (None: the per-object scores
    are not stored)."""
    try:
        ours = metrics["ours"]["per_object"][level][metric]
        theirs = metrics[baseline]["per_object"][level][metric]
    except (KeyError, TypeError):
        return None
    return sum(finite(a) and finite(b) for a, b in zip(ours, theirs))


def why_not_computed(
    metrics: dict, baseline: str, level: str, metric: str, figure: dict
) -> str | None:
    """Why this paired difference has no interval, in words; None when it has one."""
    scored = _scored_by_both(metrics, baseline, level, metric)
    bounds = all(finite(figure.get(k)) for k in ("diff", "low", "high"))
    if bounds and (scored is None or scored >= MIN_OBJECTS):
        return None
    n = (metrics.get("ours") or {}).get("n_objects")
    of = f" of the {n} held-out objects" if isinstance(n, int) else ""
    if scored == 0 or (scored is None and not bounds):
        if level == "category":
            return (
                f"no held-out category has two or more{of}: a category query needs another object "
                "of its category (evaluate on more held-out objects)"
            )
        return (
            f"no held-out object{of} has two or more views: an instance query needs another "
            "view of its object"
        )
    return (
        f"only {scored}{of} scored on {level} {metric}: a paired interval needs {MIN_OBJECTS} or "
        "more (evaluate on more held-out objects)"
    )


def marked(metrics: dict) -> dict:
    """A copy of `metrics` whose comparisons say "not computed" and why where they have no interval
    (their diff, low and high null), and whose `verdicts` are rebuilt in words from them."""
    out = copy.deepcopy(metrics)
    comparisons = out.get("comparisons")
    if not isinstance(comparisons, dict):
        return out
    for baseline, levels in comparisons.items():
        for level, figures in (levels or {}).items():
            for metric, figure in (figures or {}).items():
                if not isinstance(figure, dict):
                    continue
                why = why_not_computed(metrics, baseline, level, metric, figure)
                if why is not None:
                    figure.update(diff=None, low=None, high=None, verdict=NOT_COMPUTED, why=why)
    out["verdicts"] = {baseline: sentence(baseline, out) for baseline in comparisons}
    return out


def said(comparison: dict) -> list[tuple[str, str, dict]]:
    """(level, metric, figure) of what a comparison's verdict says: the headline figures whatever
    they show, then every other figure that loses (a win on one figure does not hide a loss on
    another)."""
    out = [
        (level, metric, (comparison.get(level) or {})[metric])
        for level, metric in HEADLINE
        if metric in (comparison.get(level) or {})
    ]
    for level in LEVELS:
        for metric, figure in (comparison.get(level) or {}).items():
            if (
                (level, metric) not in HEADLINE
                and isinstance(figure, dict)
                and figure.get("verdict") == "loses"
            ):
                out.append((level, metric, figure))
    return out


def figure_text(figure: dict) -> str:
    """`+0.012 [+0.001, +0.020]`, or `not computed: <why>`."""
    if figure.get("verdict") == NOT_COMPUTED or not all(
        finite(figure.get(k)) for k in ("diff", "low", "high")
    ):
        return f"{NOT_COMPUTED}: {figure.get('why') or 'no paired interval'}"
    return f"{figure['diff']:+.3f} [{figure['low']:+.3f}, {figure['high']:+.3f}]"


def sentence(baseline: str, metrics: dict) -> str:
    """One sentence per baseline: `against the random-init root: instance recall@1
    +0.012 [...]: beats; ...`."""
    parts = []
    for level, metric, figure in said(metrics["comparisons"][baseline]):
        text = figure_text(figure)
        parts.append(
            f"{level} {metric} {text}"
            + ("" if figure.get("verdict") == NOT_COMPUTED else f": {figure['verdict']}")
        )
    return f"against {LABELS.get(baseline, baseline)}: " + "; ".join(parts)
