"""The web viewer: `/` serves the page built from `service/web/` (`make web`), `/viewer/...`
its bundle, and `/viewer/gripper.json` the hand's dimensions from `grasp.gripper`, so the page
draws the hand the simulator builds without a copy of any number.

None of these needs a token: the page holds no data; it calls the API with the token the user
types into it. They stay out of the OpenAPI document, which describes the API.

The bundle is built, not committed (`service/web/dist/` is ignored): a service started
without it answers `/` with a 503 problem that says to run `make web`.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from fastapi import APIRouter
from fastapi.responses import FileResponse, JSONResponse, Response

from grasp import gripper
from service.errors import NotFound, ServiceError

router = APIRouter(include_in_schema=False)

WEB_DIST = Path(__file__).resolve().parent.parent / "web" / "dist"
"""What `npm run build` in `service/web/` writes: index.html and viewer/app.{js,css}."""

CONTENT_TYPES = {
    ".js": "text/javascript; charset=utf-8",
    ".css": "text/css; charset=utf-8",
    ".map": "application/json",
    ".txt": "text/plain; charset=utf-8",
}
"""The only files served from `dist/viewer/` (the bundle, its source maps and licences)."""

PAGE_HEADERS = {
    # Everything comes from this origin (no CDN); data: for the empty favicon, blob: in case
    # three.js decodes a texture of an uploaded GLB. Inline styles are set through the CSSOM.
    "Content-Security-Policy": (
        "default-src 'self'; img-src 'self' data: blob:; object-src 'none'; "
        "base-uri 'none'; frame-ancestors 'none'; form-action 'self'"
    ),
    "X-Content-Type-Options": "nosniff",
    "Referrer-Policy": "no-referrer",
    # Unhashed file names: let browsers keep them but revalidate each time.
    "Cache-Control": "no-cache",
}


class ViewerNotBuilt(ServiceError):
    status, slug, title = 503, "viewer-not-built", "Viewer not built"
    description = (
        "The web viewer's bundle is missing: run `make web` (npm ci and the build in "
        "service/web/), then reload."
    )


def _built(path: Path) -> Path:
    if not path.is_file():
        raise ViewerNotBuilt(
            f"the viewer is not built ({path.relative_to(WEB_DIST.parent)} is missing): "
            "run `make web`, then reload"
        )
    return path


@router.api_route("/", methods=["GET", "HEAD"])
async def page() -> FileResponse:
    """The viewer page."""
    return FileResponse(
        _built(WEB_DIST / "index.html"),
        media_type="text/html; charset=utf-8",
        headers=PAGE_HEADERS,
    )


@router.api_route("/favicon.ico", methods=["GET", "HEAD"])
async def favicon() -> Response:
    """No icon, and no error: browsers ask for one on every page of the service (its JSON,
    `/docs`), and a 404 there is a console error on each."""
    return Response(status_code=204, headers={"Cache-Control": "max-age=86400"})


@router.get("/viewer/gripper.json")
async def gripper_dimensions() -> JSONResponse:
    """The gripper's dimensions the page draws the open hand with (`grasp.gripper`)."""
    body: dict[str, Any] = {
        "grip_frame_offset_m": gripper.GRIP_FRAME_OFFSET_M,
        "palm_radius_m": gripper.PALM_RADIUS_M,
        "palm_depth_m": gripper.PALM_DEPTH_M,
        "spread_axis_offset_m": gripper.SPREAD_AXIS_OFFSET_M,
        "knuckle_length_m": gripper.KNUCKLE_LENGTH_M,
        "proximal_length_m": gripper.PROXIMAL_LENGTH_M,
        "distal_length_m": gripper.DISTAL_LENGTH_M,
        "finger_width_m": gripper.FINGER_WIDTH_M,
        "finger_thickness_m": gripper.FINGER_THICKNESS_M,
        "pre_grasp_distance_m": gripper.PRE_GRASP_DISTANCE_M,
        "spread_range_rad": list(gripper.SPREAD_RANGE_RAD),
    }
    return JSONResponse(body, headers={"Cache-Control": "no-cache"})


@router.api_route("/viewer/{name}", methods=["GET", "HEAD"])
async def asset(name: str) -> FileResponse:
    """A file of the viewer's bundle."""
    root = WEB_DIST / "viewer"
    if "\x00" in name:  # `resolve()` raises on it: it was a 500
        raise NotFound(f"the viewer has no file {name!r}", field="name")
    path = (root / name).resolve()
    content_type = CONTENT_TYPES.get(path.suffix)
    if content_type is None or path.parent != root.resolve() or not path.is_file():
        _built(WEB_DIST / "index.html")  # a missing bundle says so, not "no such file"
        raise NotFound(f"the viewer has no file {name!r}", field="name")
    return FileResponse(path, media_type=content_type, headers=PAGE_HEADERS)
