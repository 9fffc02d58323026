"""The trace viewer: a static page at /ui that reads the planner's own /v1 API from the browser.

The page and its files carry no trace data, so they are served without a token; every data
call the page makes goes to /v1/... and carries the bearer token the user pasted (kept in the
tab's sessionStorage). The script builds the DOM with textContent only, and the Content
Security Policy below refuses inline scripts, so a mission or an LLM answer holding
`<script>` can only ever show as text.
"""

from __future__ import annotations

from pathlib import Path

from fastapi import APIRouter, HTTPException
from fastapi.responses import FileResponse, RedirectResponse

STATIC_DIR = Path(__file__).parent / "static"

# The only files the viewer serves; a fixed table, so no request path reaches the filesystem.
STATIC_FILES: dict[str, str] = {
    "app.js": "text/javascript; charset=utf-8",
    "world.js": "text/javascript; charset=utf-8",
    "style.css": "text/css; charset=utf-8",
}

SECURITY_HEADERS: dict[str, str] = {
    "Content-Security-Policy": (
        "default-src 'none'; script-src 'self'; style-src 'self'; connect-src 'self'; "
        "img-src 'self' data:; base-uri 'none'; form-action 'none'; frame-ancestors 'none'"
    ),
    "X-Content-Type-Options": "nosniff",
    "Referrer-Policy": "no-referrer",
    # The files change with the package; a browser revalidates instead of running an old app.js.
    "Cache-Control": "no-cache",
}

router = APIRouter(tags=["ui"])


@router.get("/ui", include_in_schema=False)
def index() -> FileResponse:
    return FileResponse(STATIC_DIR / "index.html", media_type="text/html; charset=utf-8", headers=SECURITY_HEADERS)


@router.get("/ui/", include_in_schema=False)
def index_slash() -> RedirectResponse:
    # One canonical address, so relative links and shared URLs look the same.
    return RedirectResponse("/ui", status_code=308)


@router.get("/ui/static/{name}", include_in_schema=False)
def static_file(name: str) -> FileResponse:
    media_type = STATIC_FILES.get(name)
    if media_type is None:
        raise HTTPException(status_code=404, detail=f"no viewer file {name!r}; files: {', '.join(STATIC_FILES)}")
    return FileResponse(STATIC_DIR / name, media_type=media_type, headers=SECURITY_HEADERS)
