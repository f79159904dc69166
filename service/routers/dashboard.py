"""The web dashboard: GET / (the page) and GET /dashboard/<file> (its script and style sheet).

Static files shipped as package data in service/dashboard/. They hold no data: the page's script
reads everything from the public REST API (/v1/...) with the bearer token the user typed (kept in
the browser's localStorage), so serving them needs no token even when the API requires one.
"""
from __future__ import annotations

from pathlib import Path

from fastapi import APIRouter
from fastapi.responses import FileResponse

from service.errors import ApiError

router = APIRouter(tags=["dashboard"], include_in_schema=False)

DIR = Path(__file__).resolve().parent.parent / "dashboard"
TYPES = {".html": "text/html; charset=utf-8", ".js": "text/javascript; charset=utf-8",
         ".css": "text/css; charset=utf-8"}


def _file(name: str) -> FileResponse:
    path = DIR / name
    # Only the files shipped in the folder: a name is never a path (no "/", no "..").
    if "/" in name or name.startswith(".") or path.suffix not in TYPES or not _is_file(path):
        raise ApiError(404, f"no dashboard file {name}")
    # no-cache: revalidated on each load, so a farm upgrade shows the new dashboard at once.
    return FileResponse(path, media_type=TYPES[path.suffix], headers={"Cache-Control": "no-cache"})


def _is_file(path: Path) -> bool:
    try:
        return path.is_file()
    except OSError:  # a name over the file system's 255 bytes: ENAMETOOLONG, a 500 until session 33
        return False


@router.get("/")
def index():
    return _file("index.html")


@router.get("/dashboard/{name}")
def asset(name: str):
    return _file(name)
