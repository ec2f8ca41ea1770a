"""`python -m cli ...` is `curiosity ...` (child processes start the commands this way)."""

from cli.main import app

app()
