"""mypy over the torch-free packages: curiosity.service, curiosity.robot and curiosity.cli.

The folders are one package, `curiosity`, only as pyproject.toml's package-dir maps them, so this
lays them out as that package under build/typecheck (links to the folders, nothing copied) and
runs mypy on it from there; what mypy reports names the folders as they are in the tree. Its
settings are pyproject.toml's [tool.mypy]. `make lint` runs it.

    python scripts/typecheck.py [mypy options]
"""

from __future__ import annotations

import os
import subprocess
import sys
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
TREE = ROOT / "build" / "typecheck"
PACKAGES = ("curiosity.service", "curiosity.robot", "curiosity.cli")


def lay_out() -> dict[Path, Path]:
    """build/typecheck/curiosity as pyproject.toml's package-dir makes it (curiosity from
    proto/curiosity, each sub-package a link to its folder); {link: folder} of each link."""
    setup = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    folders = {name: ROOT / path for name, path in setup["package-dir"].items()}
    base = folders.pop("curiosity")
    links = {TREE / "curiosity" / entry.name: entry for entry in base.iterdir()}
    links = {link: to for link, to in links.items() if to.name != "__pycache__"}
    for name, folder in folders.items():
        links[TREE / Path(*name.split("."))] = folder
    package = TREE / "curiosity"
    package.mkdir(parents=True, exist_ok=True)
    for entry in package.iterdir():
        if entry not in links or not entry.is_symlink() or entry.readlink() != links[entry]:
            entry.unlink()
    for link, to in links.items():
        if not link.is_symlink():
            link.symlink_to(to, target_is_directory=to.is_dir())
    return links


def main() -> int:
    links = lay_out()
    packages = [arg for name in PACKAGES for arg in ("-p", name)]
    done = subprocess.run(
        [sys.executable, "-m", "mypy", *packages, *sys.argv[1:]],
        cwd=ROOT,
        env={**os.environ, "MYPYPATH": str(TREE)},
        capture_output=True,
        text=True,
    )
    out = done.stdout
    # build/typecheck/curiosity/service/x.py: service/x.py, the file in the tree
    for link, to in links.items():
        end = os.sep if to.is_dir() else ""
        out = out.replace(f"{link.relative_to(ROOT)}{end}", f"{to.relative_to(ROOT)}{end}")
    sys.stdout.write(out)
    sys.stderr.write(done.stderr)
    return done.returncode


if __name__ == "__main__":
    sys.exit(main())
