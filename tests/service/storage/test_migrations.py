"""The migrated schema equals the models, on SQLite and on PostgreSQL; the generated gRPC code is
what the .proto sources give."""

import filecmp
import subprocess
import sys
from pathlib import Path

import pytest
from alembic.autogenerate import compare_metadata
from alembic.migration import MigrationContext

from curiosity.service.storage.db import make_engine, upgrade
from curiosity.service.storage.tables import Base

ROOT = Path(__file__).resolve().parents[3]


@pytest.mark.parametrize("dialect", ["sqlite", "postgresql"])
def test_migrations_match_models(dialect, tmp_path, request):
    url = (
        f"sqlite:///{tmp_path / 'm.db'}"
        if dialect == "sqlite"
        else request.getfixturevalue("pg_database")
    )
    upgrade(url)
    engine = make_engine(url)
    with engine.connect() as conn:
        diff = compare_metadata(MigrationContext.configure(conn), Base.metadata)
    engine.dispose()
    assert diff == []


def test_generated_grpc_code_is_current(tmp_path):
    subprocess.run(
        [sys.executable, str(ROOT / "proto" / "generate.py"), str(tmp_path)],
        check=True,
        capture_output=True,
    )
    generated = sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*_pb2*.py*"))
    assert generated, "protoc produced nothing"
    for rel in generated:
        assert filecmp.cmp(tmp_path / rel, ROOT / "proto" / rel, shallow=False), (
            f"{rel} is stale: run proto/generate.py"
        )
