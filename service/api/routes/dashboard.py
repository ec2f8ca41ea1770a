"""The dashboard: static files (service/dashboard/) served at `/` and `/dashboard/<file>`.

The page itself holds no data and needs no key; every call it makes to the API carries the key
the person typed in (kept in the browser's sessionStorage). Files are served from a fixed list
read at start, so no request path ever reaches the file system."""

from pathlib import Path

from fastapi import APIRouter
from fastapi.responses import FileResponse, RedirectResponse

from curiosity.service.errors import NotFound

DASHBOARD_DIR = Path(__file__).resolve().parents[2] / "dashboard"
MEDIA_TYPES = {
    ".html": "text/html; charset=utf-8",
    ".css": "text/css; charset=utf-8",
    ".js": "text/javascript; charset=utf-8",
    ".svg": "image/svg+xml",
    ".png": "image/png",
    ".ico": "image/x-icon",
}
ASSETS = {
    p.name: p for p in sorted(DASHBOARD_DIR.iterdir()) if p.is_file() and p.suffix in MEDIA_TYPES
}
# the page and its scripts change with the release: let the browser revalidate every time
HEADERS = {"Cache-Control": "no-cache", "X-Content-Type-Options": "nosniff"}

router = APIRouter(tags=["dashboard"], include_in_schema=False)


def _file(name: str) -> FileResponse:
    path = ASSETS.get(name)
    if path is None:
        raise NotFound(f"no dashboard file {name!r}", field="path")
    return FileResponse(path, media_type=MEDIA_TYPES[path.suffix], headers=HEADERS)


@router.get("/")
def index():
    return _file("index.html")


@router.get("/dashboard")
def dashboard_root():
    return RedirectResponse("/", status_code=307)


@router.get("/dashboard/{name}")
def asset(name: str):
    return _file(name)
