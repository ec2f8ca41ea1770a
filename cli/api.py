"""The command line as a client of a running service: one HTTP client whose refusals are errors
that name what the server said (the problem+json `detail`), and the options every client command
takes (`--server`, `--key`)."""

from typing import Annotated

import httpx
import typer

Server = Annotated[str, typer.Option("--server", envvar="CURIOSITY_SERVER", help="API base URL")]
Key = Annotated[
    str, typer.Option("--key", envvar="CURIOSITY_KEY", help="API key", show_default=False)
]
SERVER = "http://127.0.0.1:8000"


class ApiError(Exception):
    """The server answered with an error status: `curiosity: 404 Not found: no job with id ...`."""

    def __init__(self, method: str, path: str, response: httpx.Response):
        self.status = response.status_code
        try:
            body = response.json()
            detail = f"{body.get('title', '')}: {body.get('detail', '')}".strip(": ")
        except ValueError:
            detail = response.text.strip()[:300]
        super().__init__(f"{method} {path}: {self.status} {detail}")


class Unreachable(Exception):
    """No answer from the server (the message names it and why)."""


class Api:
    def __init__(self, server: str, key: str | None, timeout: float | None = 60):
        if not key:
            raise typer.BadParameter(
                "an API key is required: --key or CURIOSITY_KEY", param_hint="--key"
            )
        self.server = server.rstrip("/")
        self.http = httpx.Client(
            base_url=self.server, headers={"Authorization": f"Bearer {key}"}, timeout=timeout
        )

    def request(self, method: str, path: str, **kwargs) -> httpx.Response:
        try:
            r = self.http.request(method, path, **kwargs)
        except httpx.TransportError as e:
            raise Unreachable(
                f"cannot reach {self.server}: {e or type(e).__name__} (is `curiosity serve` "
                "running? --server or CURIOSITY_SERVER)"
            ) from None
        if r.status_code >= 400:
            raise ApiError(method, path, r)
        return r

    def get(self, path: str, **kwargs):
        return self.request("GET", path, **kwargs).json()

    def post(self, path: str, **kwargs):
        return self.request("POST", path, **kwargs).json()

    def delete(self, path: str, **kwargs):
        return self.request("DELETE", path, **kwargs).json()

    def close(self) -> None:
        self.http.close()

    def __enter__(self) -> "Api":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
