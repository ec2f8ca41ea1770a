"""The in-process tests' database: SQLite in the test's own directory, migrated, disposed after."""

import pytest

from curiosity.service.config import Settings
from curiosity.service.storage.db import Database


@pytest.fixture
def session(tmp_path):
    db = Database(Settings(data_dir=tmp_path))
    with db.session() as s:
        yield s
    db.dispose()
