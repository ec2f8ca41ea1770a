"""Which stored records training can use. One accepted bad record (stored before a check existed,
or put wrong later) must never stop training forever: a record whose derived values are unusable
(not finite, out of the contract's range) or whose images no longer decode is skipped, and each
job reports what it skipped, in its events (the dashboard's job log shows them)."""

import math

from curiosity.service.interactions.schema import METRES_MAX, PIXELS_MAX, POKE_LINE_MAX
from curiosity.service.interactions.stored import Unreadable, skip_note

UNREADABLE = (
    "its images cannot be read"  # the reason when reading them fails otherwise (an I/O error)
)
IMAGES = {
    "grasp": 1,
    "poke": 1,
    "push": 2,
    "views": 2,
}  # fewest image links a record of each kind has
RANGES = {
    "grasp": {
        "u": (0, PIXELS_MAX),
        "v": (0, PIXELS_MAX),
        "angle_bin": (0, 17),
    },  # the fields training reads
    "push": {
        k: (-METRES_MAX, METRES_MAX)
        for k in ("x_start", "y_start", "x_final", "y_final", "z_height")
    },
    "poke": {
        "poke_slope": (-POKE_LINE_MAX, POKE_LINE_MAX),
        "poke_intercept": (-POKE_LINE_MAX, POKE_LINE_MAX),
    },
    "views": {},
}


def unusable(row) -> str | None:
    """Why the row's derived values cannot train (None when they can)."""
    if row.kind not in RANGES:
        return f"unknown kind {row.kind!r}"
    for name, (low, high) in RANGES[row.kind].items():
        value = getattr(row, name)
        if value is None or isinstance(value, bool) or not isinstance(value, (int, float)):
            return f"{name} is missing"
        if not math.isfinite(value) or not low <= value <= high:
            return f"{name} is out of range ({value!r})"
    if len(row.images) < IMAGES[row.kind]:
        return "images are missing"
    blob = getattr(
        row.images[0], "blob", None
    )  # the stored image's size (rows from elsewhere may lack it)
    if (
        row.kind == "grasp"
        and blob is not None
        and not (row.u < blob.width and row.v < blob.height)
    ):
        return "the grasp point is outside its image"
    return None


def add_or_skip(builder, row, skipped: list) -> None:
    """builder.add(row), or nothing of it and a note in `skipped` saying why (a builder's `add`
    raises before it stores anything of a row it cannot read)."""
    reason = unusable(row)
    if reason is None:
        try:
            builder.add(row)
            return
        except Exception as e:  # noqa: BLE001
            # an image gone or no longer decoding, a value the crop refuses
            if isinstance(e, Unreadable):
                skipped.append(skip_note(row.id, row.kind, e))
                return
            unreadable = isinstance(e, (KeyError, OSError))
            reason = UNREADABLE if unreadable else f"it cannot be used ({type(e).__name__})"
    skipped.append({"id": row.id, "kind": row.kind, "reason": reason})
