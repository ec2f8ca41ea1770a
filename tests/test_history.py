"""The repository describes the product as it is: no file names the work items or sittings it was
made in. History goes in CHANGELOG.md (and Alembic's migration files, whose names carry dates by
its convention)."""

import re
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
TEXT = (".py", ".md", ".js", ".html", ".yml", ".yaml", ".toml", ".txt", ".cfg", ".ini")
EXEMPT = ("CHANGELOG.md", "migrations/versions/")

# a work item or sitting with its number ("session", "issue", "sprint", "ticket", then the number,
# maybe after a "#"); and a bare "#" and number only after "issue", "PR" or "pull request", so that
# CSS colours and noqa comments are fine
HISTORY = re.compile(
    r"\b(session|issue|sprint|ticket)s?\s+#?\d+|\b(issue|PR|pull request) ?#\d+", re.I
)


def history_words(text: str) -> list[str]:
    return [m.group(0) for m in HISTORY.finditer(text)]


def tracked_text_files() -> list[str]:
    out = subprocess.run(
        ["git", "ls-files"], cwd=ROOT, capture_output=True, text=True, check=True
    ).stdout
    return [
        p
        for p in out.splitlines()
        if p.endswith(TEXT) and not p.startswith(EXEMPT) and (ROOT / p).is_file()
    ]


# the numbers are put in at run time ({n}), so that this file passes its own check
@pytest.mark.parametrize(
    "text, found",
    [
        ("superseded by session {n}'s table", ["session {n}"]),
        ("## Ingest (Issue {n})", ["Issue {n}"]),
        ("(sessions {n} and 12, under load)", ["sessions {n}"]),
        ("see PR #{n} and issue#{n}", ["PR #{n}", "issue#{n}"]),
        ("sprint {n}, ticket #{n}", ["sprint {n}", "ticket #{n}"]),
        ("color: #1f77b4; import x  # noqa: E402; item #{n} of a list", []),
        ("the key lives in this tab's session only (sessionStorage)", []),
        ("an advisory lock per session's transaction; issues of the day", []),
    ],
)
def test_the_check_names_work_items_and_nothing_else(text, found):
    assert history_words(text.format(n=11)) == [f.format(n=11) for f in found]


def test_no_tracked_file_names_a_session_or_an_issue():
    files = tracked_text_files()
    assert "README.md" in files and "docs/benchmarks.md" in files and "CHANGELOG.md" not in files
    found = {}
    for path in files:
        for number, line in enumerate((ROOT / path).read_text(errors="replace").splitlines(), 1):
            if words := history_words(line):
                found[f"{path}:{number}"] = words
    assert found == {}, "development history belongs in CHANGELOG.md: " + repr(found)
