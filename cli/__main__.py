"""`python -m curiosity.cli ...` is `curiosity ...` (child processes start
the commands this way)."""

from curiosity.cli.main import app

app()
