"""The live viewer in a real headless browser (Debian's chromium and chromedriver,
through selenium), against the real stack on loopback.

redis-server, the perception, registration and vlm services and the gateway as real
processes, and a second gateway on the same Redis (a replica) whose viewer the
browser uses; the phantom case (seed 11, the first 20 frames) streamed to the first
gateway with the client's ``TrackStream`` (replay schedule, fast, ``wait`` back-pressure) from a
frame generator that holds the stream after its first frame until the browser
watches, then sends a frame every 0.2 s. The browser logs in through the form, finds
the session in the list, opens its page and follows it: the page's frame counter
grows and ends at the last frame index, its branch is the one the client received
for the last frame, and the frame and the virtual view are non-uniform pictures.
"""

from __future__ import annotations

import shutil
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import cv2
import grpc
import httpx
import numpy as np
import pytest

from breathvl.io.case import read_camera
from breathvl.io.video import read_frames
from breathvl_client.grpc_track import TrackConfig, TrackOutcome, TrackStream
from tests.stack.processes import ServiceProcess, free_port
from tests.stack.services import TOKEN, Stack, running_stack

pytestmark = pytest.mark.slow
FRAMES = 20
PATIENT = "viewer-11"
PACE_S = 0.2
AUTH = [("authorization", f"Bearer {TOKEN}")]


def browser_binaries() -> tuple[str, str]:
    chromium, driver = shutil.which("chromium"), shutil.which("chromedriver")
    if chromium is None or driver is None:
        pytest.fail("chromium and chromedriver are not installed: run `make setup` (it "
                    "installs the Debian packages chromium and chromium-driver)")
    return chromium, driver


@pytest.fixture(scope="module")
def stack(tracking_case: Path, tmp_path_factory: pytest.TempPathFactory) -> Iterator[Stack]:
    with running_stack(tmp_path_factory.mktemp("viewer-stack"), {PATIENT: tracking_case}) as s:
        yield s


@pytest.fixture(scope="module")
def replica(stack: Stack, tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    """A second gateway on the stack's Redis: its REST URL."""
    ports = {"grpc": free_port(), "rest": free_port()}
    folder = tmp_path_factory.mktemp("replica")
    env = dict(stack.env(), BREATHVL_GRPC_PORT=str(ports["grpc"]),
               BREATHVL_REST_PORT=str(ports["rest"]), BREATHVL_DATA_DIR=str(folder / "data"))
    gw = ServiceProcess("gateway", env, folder / "logs", grpc_target=f"127.0.0.1:{ports['grpc']}",
                        http_url=f"http://127.0.0.1:{ports['rest']}/healthz").start()
    try:
        yield f"http://127.0.0.1:{ports['rest']}"
    finally:
        gw.stop()


@pytest.fixture
def browser() -> Iterator[object]:
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    chromium, driver = browser_binaries()
    options = webdriver.ChromeOptions()
    options.binary_location = chromium
    for arg in ("--headless=new", "--no-sandbox", "--disable-dev-shm-usage", "--disable-gpu",
                "--window-size=1280,1200", "--no-first-run", "--disable-extensions"):
        options.add_argument(arg)
    b = webdriver.Chrome(options=options, service=Service(executable_path=driver))
    b.set_page_load_timeout(120)
    try:
        yield b
    finally:
        b.quit()


def paced(frames: list[np.ndarray], watching: threading.Event) -> Iterator[np.ndarray]:
    """The first frame, then (once the browser watches: the test sets ``watching`` at
    the latest when it ends; 300 s at most) one every PACE_S."""
    yield frames[0]
    watching.wait(300)
    for f in frames[1:]:
        time.sleep(PACE_S)
        yield f


def picture_std(png: bytes) -> float:
    img = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)
    assert img is not None
    return float(img.std())


def test_the_browser_follows_a_live_session_on_another_replica(
        stack: Stack, replica: str, tracking_case: Path, browser: object, tmp_path: Path) -> None:
    from selenium.common.exceptions import StaleElementReferenceException
    from selenium.webdriver.common.by import By
    from selenium.webdriver.remote.webdriver import WebDriver
    from selenium.webdriver.support.ui import WebDriverWait

    b: WebDriver = browser  # type: ignore[assignment]
    frames = list(read_frames(tracking_case / "video.mp4"))[:FRAMES]
    k, fps = read_camera(tracking_case / "camera.json")
    cfg = TrackConfig(patient_id=PATIENT, camera=k, fps=fps, schedule="replay",
                      image_format="jpeg", fast=True, max_pending_frames=2)
    watching = threading.Event()
    result: dict[str, TrackOutcome] = {}

    def stream() -> None:
        with grpc.insecure_channel(stack.gateway) as ch:
            result["out"] = TrackStream(ch, cfg, paced(frames, watching), AUTH).run()

    # log in through the form (a wrong token first: the form says so)
    b.get(f"{replica}/viewer")  # the session is tracked by the other gateway
    assert b.current_url.endswith("/viewer/login")
    b.find_element(By.ID, "token").send_keys("not-the-token-at-all")
    b.find_element(By.ID, "login").click()
    # the form posts and the answer is a new page: until it is in, the old page's
    # elements go stale under the test
    WebDriverWait(b, 60, 0.1, ignored_exceptions=(StaleElementReferenceException,)).until(
        lambda d: "wrong token" in d.find_element(By.ID, "login-error").text)
    b.find_element(By.ID, "token").send_keys(TOKEN)
    b.find_element(By.ID, "login").click()
    WebDriverWait(b, 60).until(lambda d: d.current_url.endswith("/viewer"))
    cookies = {c["name"]: c for c in b.get_cookies()}
    assert cookies["breathvl_viewer"]["httpOnly"] and TOKEN not in cookies["breathvl_viewer"]["value"]

    streamer = threading.Thread(target=stream, daemon=True)
    streamer.start()
    try:
        # the session shows in the list; its page opens from there
        WebDriverWait(b, 180, 0.2).until(
            lambda d: d.find_elements(By.CSS_SELECTOR, "#sessions tbody tr a"))
        row = b.find_element(By.CSS_SELECTOR, "#sessions tbody tr")
        assert PATIENT in row.text and "navigator" in row.text
        row.find_element(By.TAG_NAME, "a").click()
        WebDriverWait(b, 60, 0.1).until(  # the state event came: the page is subscribed
            lambda d: len(d.find_element(By.ID, "session-id").text) == 32)
        watching.set()
        WebDriverWait(b, 60, 0.1).until(
            lambda d: d.find_element(By.ID, "frame-index").text.isdigit())
        seen: list[int] = []
        deadline = time.monotonic() + 180  # the loop ends when the session has closed
        while time.monotonic() < deadline:
            text = b.find_element(By.ID, "frame-index").text
            if text.isdigit() and (not seen or int(text) != seen[-1]):
                seen.append(int(text))
            if b.find_element(By.ID, "state").text == "closed":
                break
            time.sleep(0.1)
        streamer.join(120)
    finally:
        watching.set()
    out = result["out"]
    assert out.error is None, out.error
    _, _, recs = out.collector.records()
    assert [r["frame"] for r in recs] == list(range(FRAMES))
    assert b.find_element(By.ID, "state").text == "closed"
    # the counter grew with the stream and ended at the last frame
    assert seen == sorted(seen) and len(set(seen)) >= 5, seen
    assert b.find_element(By.ID, "frame-index").text == str(FRAMES - 1)
    assert b.find_element(By.ID, "frames-tracked").text == str(FRAMES)
    assert b.find_element(By.ID, "branch").text == (recs[-1]["branch"] or "\u2013")
    assert b.find_element(By.ID, "session-id").text == out.collector.statuses[0]["session_id"]
    # the last pose's virtual view is always rendered; frames came as thumbnails
    WebDriverWait(b, 60, 0.1).until(
        lambda d: d.find_element(By.ID, "view-at").text == str(FRAMES - 1))
    assert b.find_element(By.ID, "frame-at").text.isdigit()
    for image in ("frame", "view"):
        el = b.find_element(By.ID, image)
        assert b.execute_script("return arguments[0].naturalWidth", el) > 0, image
        assert picture_std(el.screenshot_as_png) > 8.0, image
    for canvas in ("coronal", "sagittal"):
        assert picture_std(b.find_element(By.ID, canvas).screenshot_as_png) > 5.0, canvas
    shot = tmp_path / "viewer.png"
    b.save_screenshot(str(shot))
    assert picture_std(shot.read_bytes()) > 10.0
    print(f"viewer screenshot: {shot}")


def test_the_data_routes_answer_401_without_auth_and_404_naming_an_unknown_session(
        stack: Stack) -> None:
    unknown = "0123456789abcdef" * 2
    auth = {"Authorization": f"Bearer {TOKEN}"}
    r = httpx.get(f"{stack.rest}/viewer/api/sessions/{unknown}/events")
    assert r.status_code == 401 and "/viewer/login" in r.json()["detail"]
    r = httpx.get(f"{stack.rest}/viewer/api/sessions/{unknown}/events", headers=auth)
    assert r.status_code == 404 and unknown in r.json()["detail"]
    login = httpx.post(f"{stack.rest}/viewer/login", data={"token": TOKEN})
    assert login.status_code == 303
    cookie = login.cookies["breathvl_viewer"]
    assert httpx.get(f"{stack.rest}/viewer/api/sessions",
                     cookies={"breathvl_viewer": cookie}).status_code == 200
    r = httpx.get(f"{stack.rest}/v1/patients", headers={"Cookie": f"breathvl_viewer={cookie}"})
    assert r.status_code == 401
