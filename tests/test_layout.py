"""The dependency rules of the layout, read from every module's imports (ast, not a grep): a rule
broken anywhere fails here, naming the file, the line and the import."""

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def imports(path: Path) -> list[tuple[int, str]]:
    """(line, module) of every import in the file, at any depth (imports inside functions count)."""
    out = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            out += [(node.lineno, alias.name) for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            out.append((node.lineno, node.module))
            # `from service import x` imports service.x
            out += [(node.lineno, f"{node.module}.{alias.name}") for alias in node.names]
    return out


def broken(files: str, forbidden: tuple[str, ...]) -> list[str]:
    found = []
    for path in sorted(ROOT.glob(files)):
        for line, module in imports(path):
            if any(module == f or module.startswith(f + ".") for f in forbidden):
                found.append(f"{path.relative_to(ROOT)}:{line} imports {module}")
    return found


RULES = [
    # the library never imports the torch side, the robot, or the entry points; it
    # enqueues by task name
    ("service/**/*.py", ("curiosity.workers", "curiosity.robot", "curiosity.cli", "torch")),
    # the two transports are thin over the same domain functions and never reach into each other
    ("service/api/**/*.py", ("curiosity.service.rpc",)),
    ("service/rpc/**/*.py", ("curiosity.service.api",)),
    # the store processes serve both transports: the gRPC form of a record is interactions/wire.py
    ("service/interactions/group_commit.py", ("curiosity.service.rpc", "curiosity.service.api")),
    # the request path imports no format library: an export is written by a worker or the CLI
    *[
        (
            f"service/{t}/**/*.py",
            (
                "pyarrow",
                "mlflow",
                "datasets",
                "webdataset",
                "curiosity.service.exchange.hf",
                "curiosity.service.exchange.wds",
                "curiosity.service.exchange.export",
            ),
        )
        for t in ("api", "rpc")
    ],
    # the robot talks to the service over the wire only
    ("robot/**/*.py", ("curiosity.service", "curiosity.workers", "curiosity.cli")),
    # the torch side never imports the transports or the entry points
    ("workers/**/*.py", ("curiosity.service.api", "curiosity.service.rpc", "curiosity.cli")),
    # benchmarks stand on the product, not on the tests' helpers
    ("bench/**/*.py", ("tests",)),
    # so do the scripts (the tests use them, not the other way round)
    ("scripts/**/*.py", ("tests",)),
    # one namespace: the folders are imported as curiosity.service, curiosity.workers, ... only
    *[
        (f"{folder}/**/*.py", ("service", "workers", "cli", "robot"))
        for folder in (
            "service",
            "workers",
            "cli",
            "robot",
            "tests",
            "bench",
            "scripts",
            "migrations",
            "proto",
        )
    ],
]


@pytest.mark.parametrize("files,forbidden", RULES, ids=[f"{f} !-> {','.join(x)}" for f, x in RULES])
def test_import_direction(files, forbidden):
    assert list(ROOT.glob(files)), f"no files match {files}: the rule checks nothing"
    assert broken(files, forbidden) == []


def test_a_broken_rule_is_found(tmp_path):
    """The check itself: an import of each form, at any depth, is seen."""
    bad = tmp_path / "bad.py"
    bad.write_text(
        "import os\n\ndef f():\n    from curiosity.workers.train import train\n"
        "    import torch.nn\n"
    )
    assert [m for _, m in imports(bad)] == [
        "os",
        "curiosity.workers.train",
        "curiosity.workers.train.train",
        "torch.nn",
    ]
