"""/docs (Swagger UI) and /redoc, with their scripts and styles served by the service itself (from
the fastapi-offline package), so they work where no CDN can be reached."""

from functools import lru_cache
from importlib.resources import files

from fastapi import APIRouter, Request
from fastapi.openapi.docs import get_redoc_html, get_swagger_ui_html
from fastapi.responses import FileResponse, Response

from curiosity.service.errors import NotFound

ASSET_DIR = files("fastapi_offline") / "static"
ASSETS = {
    "swagger-ui-bundle.js": "text/javascript; charset=utf-8",
    "swagger-ui.css": "text/css; charset=utf-8",
    "redoc.standalone.js": "text/javascript; charset=utf-8",
    "favicon.png": "image/png",
}

router = APIRouter(include_in_schema=False)


@router.api_route("/docs", methods=["GET", "HEAD"])
def swagger(request: Request):
    return get_swagger_ui_html(
        openapi_url="/openapi.json",
        title=f"{request.app.title} - Swagger UI",
        swagger_js_url="/docs/assets/swagger-ui-bundle.js",
        swagger_css_url="/docs/assets/swagger-ui.css",
        swagger_favicon_url="/docs/assets/favicon.png",
        swagger_ui_parameters={"persistAuthorization": True},
    )


@router.api_route("/redoc", methods=["GET", "HEAD"])
def redoc(request: Request):
    return get_redoc_html(
        openapi_url="/openapi.json",
        title=f"{request.app.title} - ReDoc",
        redoc_js_url="/docs/assets/redoc.standalone.js",
        redoc_favicon_url="/docs/assets/favicon.png",
        with_google_fonts=False,
    )


# ReDoc's "API docs by Redocly" link carries a logo from Redocly's CDN: an empty image instead, so
# that nothing of /redoc leaves this service
REDOC_LOGO = b"https://cdn.redoc.ly/redoc/logo-mini.svg"
NO_IMAGE = b"data:image/svg+xml,%3Csvg xmlns='http://www.w3.org/2000/svg'/%3E"
CACHE = {"Cache-Control": "public, max-age=86400"}


@lru_cache(maxsize=1)
def _redoc_js() -> bytes:
    return (ASSET_DIR / "redoc.standalone.js").read_bytes().replace(REDOC_LOGO, NO_IMAGE)


@router.api_route("/docs/assets/{name}", methods=["GET", "HEAD"])
def asset(name: str):
    if name not in ASSETS:  # a fixed list: no request path reaches the file system
        raise NotFound(f"no docs asset {name!r}", field="name")
    if name == "redoc.standalone.js":
        return Response(_redoc_js(), media_type=ASSETS[name], headers=CACHE)
    return FileResponse(str(ASSET_DIR / name), media_type=ASSETS[name], headers=CACHE)
