"""The live viewer's routes (``/viewer...``; not in the OpenAPI document, which is
the ``/v1`` API's).

Pages (``/viewer``, ``/viewer/sessions/{id}``) need the login cookie (without it:
a redirect to the login form); the data routes (``/viewer/api/...``) take the
cookie or the bearer header (without either: 401). ``/viewer/login`` (POST, form
field ``token``) sets the cookie, ``/viewer/logout`` (POST) clears it; see
:mod:`services.gateway.viewer.auth`. The cookie's path is ``/viewer``: a browser
never sends it to ``/v1``, and ``/v1`` would not take it anyway.
"""

from __future__ import annotations

import html
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any

import numpy as np
from fastapi import APIRouter, Depends, Form, HTTPException, Request
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import HTMLResponse, RedirectResponse, Response, StreamingResponse
from fastapi.staticfiles import StaticFiles

from services.common.auth import bearer_matches
from services.common.maps import MapStore
from services.common.metrics import ERRORS
from services.gateway.rest.deps import AUTH_HEADERS, SERVICE, GatewayState
from services.gateway.settings import GatewaySettings
from services.gateway.viewer.auth import COOKIE_NAME, CookieSigner, load_cookie_key
from services.gateway.viewer.events import CLOSED_TTL_S, list_states, read_state
from services.gateway.viewer.stream import ViewerHub

STATIC = Path(__file__).resolve().parents[1] / "viewer" / "static"
COOKIE_PATH = "/viewer"
VIEWER_AUTH_DETAIL = ("missing or wrong credentials: log in at /viewer/login, or send the "
                      "header Authorization: Bearer <token>")
MAX_POINTS_PER_BRANCH = 48
PAGE_HEADERS = {
    "Content-Security-Policy": "default-src 'self'; img-src 'self' data:; script-src 'self'; "
                               "style-src 'self'; connect-src 'self'; frame-ancestors 'none'; "
                               "form-action 'self'; base-uri 'none'",
    "X-Content-Type-Options": "nosniff", "Referrer-Policy": "no-referrer",
    "Cache-Control": "no-store",
}

router = APIRouter(include_in_schema=False)


@dataclass
class ViewerState:
    """The viewer's pieces, built once per app."""

    signer: CookieSigner
    hub: ViewerHub
    gateway: GatewayState
    secure_cookie: bool


def viewer_state(settings: GatewaySettings, gateway: GatewayState) -> ViewerState:
    """Raises ConfigError for an unusable BREATHVL_VIEWER_COOKIE_KEY_FILE."""
    signer = CookieSigner(gateway.token, load_cookie_key(settings.viewer_cookie_key_file),
                          settings.viewer_login_s)
    hub = ViewerHub(settings.redis_url, MapStore(gateway.redis), settings.viewer_render_fps)
    return ViewerState(signer, hub, gateway, secure_cookie=settings.tls_cert is not None)


def static_files() -> StaticFiles:
    """The page's scripts and stylesheet (``/viewer/static``; no token: no data)."""
    return StaticFiles(directory=STATIC)


def get_viewer(request: Request) -> ViewerState:
    v: ViewerState = request.app.state.viewer
    return v


Viewer = Annotated[ViewerState, Depends(get_viewer)]


def logged_in(request: Request, v: ViewerState) -> bool:
    """The login cookie is valid (pages take only the cookie)."""
    return v.signer.valid(request.cookies.get(COOKIE_NAME))


def require_viewer(request: Request, v: Viewer) -> ViewerState:
    """The viewer's data routes: the login cookie or the bearer header, else 401."""
    if logged_in(request, v) or bearer_matches(request.headers.get("authorization"),
                                               v.gateway.token):
        return v
    ERRORS.labels(service=SERVICE, kind="unauthorized").inc()
    raise HTTPException(status_code=401, detail=VIEWER_AUTH_DETAIL, headers=AUTH_HEADERS)


Authorized = Annotated[ViewerState, Depends(require_viewer)]


def _page(name: str, status: int = 200, **values: str) -> HTMLResponse:
    text = (STATIC / name).read_text()
    for key, value in values.items():
        text = text.replace("{{" + key + "}}", html.escape(value))
    return HTMLResponse(text, status_code=status, headers=PAGE_HEADERS)


def _to_login() -> RedirectResponse:
    return RedirectResponse("/viewer/login", status_code=303, headers={"Cache-Control": "no-store"})


def _unknown(session_id: str) -> str:
    return (f"no session {session_id!r} in the viewer's registry: it is not open on any "
            f"gateway of this Redis, or it closed more than {CLOSED_TTL_S} s ago")


@router.get("/viewer")
def index(request: Request, v: Viewer) -> Response:
    if not logged_in(request, v):
        return _to_login()
    return _page("index.html")


@router.get("/viewer/login")
def login_form() -> HTMLResponse:
    return _page("login.html", message="")


@router.post("/viewer/login")
def login(v: Viewer, token: Annotated[str, Form()] = "") -> Response:
    if not v.signer.token_matches(token):
        ERRORS.labels(service=SERVICE, kind="unauthorized").inc()
        return _page("login.html", status=401, message="wrong token: give the gateway's "
                     "API token (BREATHVL_API_TOKEN_FILE or BREATHVL_API_TOKEN)")
    response = RedirectResponse("/viewer", status_code=303)
    response.set_cookie(COOKIE_NAME, v.signer.issue(), max_age=v.signer.lifetime_s,
                        path=COOKIE_PATH, httponly=True, samesite="strict",
                        secure=v.secure_cookie)
    return response


@router.post("/viewer/logout")
def logout(v: Viewer) -> Response:
    response = _to_login()
    response.delete_cookie(COOKIE_NAME, path=COOKIE_PATH, httponly=True, samesite="strict",
                           secure=v.secure_cookie)
    return response


@router.get("/viewer/sessions/{session_id}")
def session_page(request: Request, v: Viewer, session_id: str) -> Response:
    if not logged_in(request, v):
        return _to_login()
    if read_state(v.gateway.redis, session_id) is None:
        return _page("missing.html", status=404, message=_unknown(session_id))
    return _page("session.html")


def _state(v: ViewerState, session_id: str) -> dict[str, Any]:
    state = read_state(v.gateway.redis, session_id)
    if state is None:
        raise HTTPException(status_code=404, detail=_unknown(session_id))
    return state


@router.get("/viewer/api/sessions")
def sessions(v: Authorized) -> dict[str, Any]:
    """The sessions of every gateway sharing this Redis, open ones first."""
    return {"sessions": list_states(v.gateway.redis)}


@router.get("/viewer/api/sessions/{session_id}")
def session(v: Authorized, session_id: str) -> dict[str, Any]:
    """One session's state, its recent path included."""
    return _state(v, session_id)


@router.get("/viewer/api/sessions/{session_id}/map")
def session_map(v: Authorized, session_id: str) -> dict[str, Any]:
    """The centerline of the session's map: ``orientation`` and ``branches``
    (``name``, ``parent``, ``points``: at most 48 per branch, mm, the map's frame)."""
    state = _state(v, session_id)
    tree = v.hub.map(state["patient_id"], int(state["map_version"])).tree
    branches = []
    for b in tree:
        pts = np.asarray(b.points)
        if len(pts) > MAX_POINTS_PER_BRANCH:
            pts = pts[np.unique(np.linspace(0, len(pts) - 1, MAX_POINTS_PER_BRANCH).round()
                                .astype(int))]
        branches.append({"name": b.name, "parent": b.parent,
                         "points": np.round(pts, 2).tolist()})
    return {"orientation": tree.orientation or "", "branches": branches}


@router.get("/viewer/api/sessions/{session_id}/events")
async def session_events(v: Authorized, session_id: str) -> StreamingResponse:
    """The session's server-sent events (:mod:`services.gateway.viewer.stream`)."""
    state = await run_in_threadpool(_state, v, session_id)
    return StreamingResponse(v.hub.events(state), media_type="text/event-stream",
                             headers={"Cache-Control": "no-store", "X-Accel-Buffering": "no"})
