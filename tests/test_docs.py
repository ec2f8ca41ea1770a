"""The docs tell the truth about the settings and the commands."""

import re
from pathlib import Path

from curiosity.service.config import Settings

ROOT = Path(__file__).resolve().parents[1]


def test_every_setting_is_in_the_settings_doc():
    doc = (ROOT / "docs" / "settings.md").read_text()
    missing = [
        f"CURIOSITY_{name.upper()}"
        for name in Settings.model_fields
        if f"`CURIOSITY_{name.upper()}`" not in doc
    ]
    assert missing == []


def test_the_readme_links_only_to_files_that_exist():
    for path in (
        "README.md",
        *(p.relative_to(ROOT).as_posix() for p in (ROOT / "docs").glob("*.md")),
    ):
        text = (ROOT / path).read_text()
        for target in re.findall(r"\]\(([^)#:]+)(?:#[^)]*)?\)", text):
            assert (ROOT / path).parent.joinpath(target).resolve().exists(), (path, target)


def test_ci_runs_the_readme_test_command():
    assert "make test" in (ROOT / "README.md").read_text()
    assert "make test" in (ROOT / ".ci" / "run").read_text()
