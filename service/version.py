"""The release, as the package metadata says it (pyproject.toml)."""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("curiosity")
except PackageNotFoundError:  # run from a tree that is not installed
    __version__ = "0.0.0+unknown"
