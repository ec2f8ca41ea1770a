"""Scripts that people run and the tests use: `python scripts/<name>.py`."""
