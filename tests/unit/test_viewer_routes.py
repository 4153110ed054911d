"""The viewer's routes and its event publisher, without a browser and without Redis:
the registry lives in a small in-memory stand-in for the few Redis commands they
use (get/set/mget, a sorted set, publish, PUBSUB NUMSUB, a pipeline).

Login (wrong token: 401, no cookie; right token: an HttpOnly, SameSite=Strict
cookie, Secure under TLS), the cookie refused by /v1, the data routes' 401 and 404,
and a session published by :class:`ViewerPublisher` listed by the routes.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest
import redis
from fastapi.testclient import TestClient

from breathvl.geometry import Intrinsics
from breathvl_wire.v1 import common_pb2, tracking_pb2
from services.gateway.rest import create_app
from services.gateway.settings import GatewaySettings
from services.gateway.viewer.auth import COOKIE_NAME
from services.gateway.viewer.events import REGISTRY_KEY, channel, state_key
from services.gateway.viewer.publisher import ViewerPublisher

TOKEN = "viewer-unit-token-0123456789"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
SID = "ab" * 16


class MemoryRedis:
    """The Redis commands of the viewer's registry, in memory (TTLs ignored). With
    ``stall`` a command hangs until it is set (``stalled_out`` if 60 s pass first)."""

    def __init__(self, subscribers: int = 1, fail: bool = False,
                 stall: threading.Event | None = None) -> None:
        self.kv: dict[str, bytes] = {}
        self.zsets: dict[str, dict[str, float]] = {}
        self.published: list[tuple[str, str]] = []
        self.subscribers = subscribers
        self.fail = fail
        self.stall = stall
        self.stalled_out = False
        self.lock = threading.Lock()

    def _check(self) -> None:
        if self.stall is not None and not self.stall.wait(60):
            self.stalled_out = True
        if self.fail:
            raise redis.ConnectionError("Redis is down (test)")

    def get(self, key: str) -> bytes | None:
        self._check()
        return self.kv.get(key)

    def mget(self, keys: list[str]) -> list[bytes | None]:
        return [self.kv.get(k) for k in keys]

    def set(self, key: str, value: str, ex: int | None = None) -> None:
        self._check()
        self.kv[key] = value.encode()

    def zadd(self, key: str, mapping: dict[str, float]) -> None:
        self.zsets.setdefault(key, {}).update(mapping)

    def zremrangebyscore(self, key: str, lo: Any, hi: float) -> None:
        z = self.zsets.get(key, {})
        for m in [m for m, s in z.items() if s <= hi]:
            del z[m]

    def zrangebyscore(self, key: str, lo: float, hi: Any) -> list[bytes]:
        return [m.encode() for m, s in self.zsets.get(key, {}).items() if s >= lo]

    def publish(self, ch: str, data: str) -> None:
        self._check()
        with self.lock:
            self.published.append((ch, data))

    def pubsub_numsub(self, ch: str) -> list[tuple[bytes, int]]:
        self._check()
        return [(ch.encode(), self.subscribers)]

    def pipeline(self, transaction: bool = True) -> MemoryRedis:
        return self

    def execute(self) -> None:
        pass


def settings(tmp_path: Path, **kw: Any) -> GatewaySettings:
    base: dict[str, Any] = {"redis_url": "redis://127.0.0.1:9/0", "api_token": TOKEN,
                            "api_token_file": None, "data_dir": tmp_path / "data",
                            "viewer_render_fps": 0}
    return GatewaySettings(**(base | kw))


@pytest.fixture
def memory() -> MemoryRedis:
    return MemoryRedis()


@pytest.fixture
def client(tmp_path: Path, memory: MemoryRedis) -> Iterator[TestClient]:
    app = create_app(settings(tmp_path))
    app.state.gateway.redis = memory  # the routes' registry reads
    with TestClient(app, follow_redirects=False) as c:
        yield c


def login(client: TestClient) -> str:
    r = client.post("/viewer/login", data={"token": TOKEN})
    assert r.status_code == 303 and r.headers["location"] == "/viewer"
    return r.cookies[COOKIE_NAME]


def fake_session(sid: str = SID) -> SimpleNamespace:
    return SimpleNamespace(
        id=sid, patient_id="patient-7", version=2, method=SimpleNamespace(name="navigator"),
        schedule="replay", fps=30.0, resumed=False,
        intrinsics=Intrinsics(fx=100.0, fy=100.0, cx=80.0, cy=60.0, width=160, height=120),
        tracker=SimpleNamespace(tree=SimpleNamespace(orientation="LPS")),
        frames_tracked=0, frames_dropped=0, frames_rejected=0)


def pose(frame: int, branch: str = "RMB") -> tracking_pb2.PoseUpdate:
    return tracking_pb2.PoseUpdate(
        frame=frame, timestamp=frame / 30.0, branch=branch, insertion_depth=0.25,
        status="ok", cost=float("nan"), latency_ms={"gateway": 12.5, "perception": 4.0},
        pose=common_pb2.Pose(position=common_pb2.Vec3(x=1.0, y=2.0, z=float(frame)),
                             orientation=common_pb2.Quaternion(w=1.0),
                             rotation=np.eye(3).ravel().tolist()),
        tracking_state="tracking", confidence=0.875, position_spread_mm=1.5)


def test_a_wrong_token_gets_401_and_no_cookie(client: TestClient) -> None:
    for data in ({"token": "wrong-token-wrong-token"}, {"token": ""}, {}):
        r = client.post("/viewer/login", data=data)
        assert r.status_code == 401, data
        assert "set-cookie" not in r.headers
        assert "wrong token" in r.text
    assert client.get("/viewer").status_code == 303  # still logged out


def test_the_right_token_sets_an_httponly_strict_cookie_that_holds_no_token(
        client: TestClient) -> None:
    r = client.post("/viewer/login", data={"token": TOKEN})
    assert r.status_code == 303
    cookie = r.headers["set-cookie"]
    assert cookie.startswith(f"{COOKIE_NAME}=") and TOKEN not in cookie
    attrs = {a.strip().split("=")[0].lower(): a for a in cookie.split(";")}
    assert "httponly" in attrs and attrs["samesite"].strip().lower() == "samesite=strict"
    assert attrs["path"].strip() == "Path=/viewer" and "secure" not in attrs
    page = client.get("/viewer")
    assert page.status_code == 200 and 'data-page="list"' in page.text
    assert "script-src 'self'" in page.headers["content-security-policy"]


def test_the_cookie_is_secure_when_the_gateway_speaks_tls(tmp_path: Path) -> None:
    app = create_app(settings(tmp_path, tls_cert=tmp_path / "c.pem", tls_key=tmp_path / "k.pem"))
    with TestClient(app, follow_redirects=False) as c:
        r = c.post("/viewer/login", data={"token": TOKEN})
    assert "secure" in [a.strip().lower() for a in r.headers["set-cookie"].split(";")]


def test_the_cookie_does_not_open_the_v1_api(client: TestClient) -> None:
    value = login(client)
    for path in ("/v1/patients", "/v1/jobs", "/v1/recordings"):
        r = client.get(path, headers={"Cookie": f"{COOKIE_NAME}={value}"})
        assert r.status_code == 401 and "Authorization: Bearer" in r.json()["detail"]


def test_the_data_routes_need_the_cookie_or_the_bearer_header(client: TestClient) -> None:
    client.cookies.clear()
    for path in ("/viewer/api/sessions", f"/viewer/api/sessions/{SID}",
                 f"/viewer/api/sessions/{SID}/events", f"/viewer/api/sessions/{SID}/map"):
        for headers in ({}, {"Authorization": "Bearer wrong-token-wrong-token"},
                        {"Cookie": f"{COOKIE_NAME}=1999999999.{'0' * 64}"}):
            r = client.get(path, headers=headers)
            assert r.status_code == 401, (path, headers)
            assert "/viewer/login" in r.json()["detail"]
    assert client.get("/viewer/api/sessions", headers=AUTH).json() == {"sessions": []}
    login(client)
    assert client.get("/viewer/api/sessions").status_code == 200


def test_pages_without_the_cookie_go_to_the_login_form(client: TestClient) -> None:
    for path in ("/viewer", f"/viewer/sessions/{SID}"):
        r = client.get(path, headers=AUTH)  # pages take only the cookie
        assert r.status_code == 303 and r.headers["location"] == "/viewer/login"
    form = client.get("/viewer/login")
    assert form.status_code == 200 and 'name="token"' in form.text and "{{" not in form.text
    assert client.get("/viewer/static/viewer.js").status_code == 200


def test_an_unknown_session_is_404_naming_it(client: TestClient) -> None:
    login(client)
    for sid in (SID, "not-a-session-id"):
        for path in (f"/viewer/api/sessions/{sid}", f"/viewer/api/sessions/{sid}/events",
                     f"/viewer/api/sessions/{sid}/map"):
            r = client.get(path)
            assert r.status_code == 404 and sid in r.json()["detail"], path
        page = client.get(f"/viewer/sessions/{sid}")
        assert page.status_code == 404 and sid in page.text


def test_logout_clears_the_cookie(client: TestClient) -> None:
    login(client)
    r = client.post("/viewer/logout")
    assert r.status_code == 303 and r.headers["location"] == "/viewer/login"
    cookie = r.headers["set-cookie"].lower()
    assert cookie.startswith(f"{COOKIE_NAME}=") and "max-age=0" in cookie
    assert client.get("/viewer").status_code == 303


def test_a_published_session_is_listed_with_its_pose_and_path(
        client: TestClient, memory: MemoryRedis) -> None:
    pub = ViewerPublisher(memory, frame_fps=100.0)  # type: ignore[arg-type]
    s = fake_session()
    pub.opened(s)  # type: ignore[arg-type]
    frame = np.full((120, 160, 3), 90, np.uint8)
    for i in range(3):
        s.frames_tracked = i + 1
        pub.tracked(s, frame, pose(i))  # type: ignore[arg-type]
        deadline = time.monotonic() + 5
        while len(memory.published) <= i and time.monotonic() < deadline:
            time.sleep(0.01)  # handled: the publisher now knows the session is watched
        time.sleep(0.02)  # past the thumbnails' interval (10 ms)
    pub.closed(s)  # type: ignore[arg-type]
    pub.close()
    listed = client.get("/viewer/api/sessions", headers=AUTH).json()["sessions"]
    assert [x["session_id"] for x in listed] == [SID]
    x = listed[0]
    assert (x["patient_id"], x["method"], x["state"], x["frames_tracked"], x["map_version"]) \
        == ("patient-7", "navigator", "closed", 3, 2)
    assert x["last"]["frame"] == 2 and x["last"]["branch"] == "RMB"
    assert x["last"]["confidence"] == 0.875 and x["last"]["latency_ms"]["gateway"] == 12.5
    assert "path" not in x
    one = client.get(f"/viewer/api/sessions/{SID}", headers=AUTH).json()
    assert one["path"] == [[1.0, 2.0, 0.0], [1.0, 2.0, 1.0], [1.0, 2.0, 2.0]]
    events = [e for ch, e in memory.published if ch == channel(SID)]
    assert len(events) == 4 and '"type":"closed"' in events[-1]
    # frame 0 came before the publisher knew someone watched; then the thumbnails
    assert ['"jpeg":' in e for e in events[:3]] == [False, True, True]
    # a closed session's event stream: its state, then closed, then the end
    r = client.get(f"/viewer/api/sessions/{SID}/events", headers=AUTH)
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/event-stream")
    assert r.text.startswith("event: state\n") and "event: closed\n" in r.text


def test_nobody_watching_publishes_no_pose_events_but_keeps_the_registry() -> None:
    memory = MemoryRedis(subscribers=0)
    pub = ViewerPublisher(memory, frame_fps=5.0)  # type: ignore[arg-type]
    s = fake_session()
    pub.opened(s)  # type: ignore[arg-type]
    pub.tracked(s, np.zeros((120, 160, 3), np.uint8), pose(0))  # type: ignore[arg-type]
    pub.close()
    assert memory.published == []
    assert state_key(SID) in memory.kv and SID in memory.zsets[REGISTRY_KEY]


def test_a_failing_redis_or_a_full_queue_never_reaches_the_caller() -> None:
    stall = threading.Event()  # Redis hangs until the calls are done, then fails
    memory = MemoryRedis(fail=True, stall=stall)
    pub = ViewerPublisher(memory, frame_fps=5.0, queue_size=2)  # type: ignore[arg-type]
    s = fake_session()
    pub.opened(s)  # type: ignore[arg-type]
    for i in range(500):  # the publisher's thread hangs on the first event: the queue fills
        pub.tracked(s, np.zeros((120, 160, 3), np.uint8), pose(i))  # type: ignore[arg-type]
    pub.closed(s)  # type: ignore[arg-type]
    stall.set()
    assert not memory.stalled_out  # nothing waited for Redis
    pub.close()
    assert memory.kv == {} and memory.published == []
