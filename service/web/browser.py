"""Headless Chromium driving the viewer page, for its browser test and the README screenshot.

Chromium and its driver are Debian's (`chromium`, `chromium-driver`; `make install` adds them),
driven through selenium (the `[dev]` extra). WebGL runs on the CPU through SwiftShader, as
these machines have no GPU. Nothing here is imported by the API.
"""

from __future__ import annotations

import io
import logging
import os
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar

import httpx

log = logging.getLogger(__name__)

CHROMIUM_BINARY = Path("/usr/bin/chromium")
CHROMEDRIVER_BINARY = Path("/usr/bin/chromedriver")
CHROMIUM_FLAGS = (
    "--headless=new",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--disable-dev-shm-usage",
    # WebGL without a GPU: ANGLE on SwiftShader (CPU).
    "--use-angle=swiftshader",
    "--enable-unsafe-swiftshader",
    # No host name resolves: a page may load only from the service (a loopback IP), as on a
    # cell network without internet; a script or stylesheet from a CDN fails in the test.
    "--host-resolver-rules=MAP * ~NOTFOUND, EXCLUDE 127.0.0.1, EXCLUDE localhost",
)
WINDOW_PX = (1400, 860)
REPO_ROOT = Path(__file__).resolve().parents[2]

T = TypeVar("T")


class BrowserUnavailable(RuntimeError):
    """Chromium, chromedriver or selenium is not installed."""


def missing_browser() -> str | None:
    """Why a browser session cannot start here, or None when it can."""
    for binary in (CHROMIUM_BINARY, CHROMEDRIVER_BINARY):
        if not binary.exists():
            return f"{binary} is missing (apt-get install chromium chromium-driver)"
    try:
        import selenium  # noqa: F401
    except ImportError:
        return "selenium is not installed (pip install -e '.[dev]')"
    return None


@contextmanager
def chromium(window_px: tuple[int, int] = WINDOW_PX) -> Iterator[Any]:
    """A headless Chromium (selenium WebDriver) with a fresh profile, closed on exit.

    The browser's console is kept (`console_errors` reads it)."""
    why = missing_browser()
    if why is not None:
        raise BrowserUnavailable(why)
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    with tempfile.TemporaryDirectory(prefix="hgg-chromium-") as profile:
        options = webdriver.ChromeOptions()
        options.binary_location = str(CHROMIUM_BINARY)
        for flag in CHROMIUM_FLAGS:
            options.add_argument(flag)
        options.add_argument(f"--user-data-dir={profile}")
        options.add_argument(f"--window-size={window_px[0]},{window_px[1]}")
        options.set_capability("goog:loggingPrefs", {"browser": "ALL"})
        driver = webdriver.Chrome(service=Service(str(CHROMEDRIVER_BINARY)), options=options)
        try:
            yield driver
        finally:
            driver.quit()


def console_errors(driver: Any) -> list[str]:
    """The SEVERE entries of the page's console since the last call (errors, uncaught
    exceptions, failed loads)."""
    return [e["message"] for e in driver.get_log("browser") if e.get("level") == "SEVERE"]


def wait_until(driver: Any, condition: Callable[[Any], T], timeout_s: float, what: str) -> T:
    """`condition(driver)` once truthy; a TimeoutError naming `what` (and the page's shown
    errors) otherwise."""
    from selenium.common.exceptions import StaleElementReferenceException, TimeoutException
    from selenium.webdriver.support.ui import WebDriverWait

    # The page re-renders parts of itself while it polls (the job status, the grasp list): an
    # element found in one poll may be gone by the time it is read, which is not a failure.
    wait = WebDriverWait(
        driver, timeout_s, poll_frequency=0.1, ignored_exceptions=(StaleElementReferenceException,)
    )
    try:
        return wait.until(condition)
    except TimeoutException:
        shown = page_errors(driver)
        raise TimeoutError(
            f"waited {timeout_s:.0f} s for {what}; errors on the page: {shown or 'none'}"
        ) from None


def body_data(driver: Any, key: str) -> str | None:
    """`document.body.dataset[key]`: the page's progress marks (`ready`, `mesh`, `grasps`)."""
    value = driver.execute_script("return document.body.dataset[arguments[0]] ?? null", key)
    return None if value is None else str(value)


def frames(driver: Any) -> int:
    return int(driver.execute_script("return window.hggViewer ? window.hggViewer.frames() : 0"))


def open_viewer(driver: Any, base_url: str, object_id: str, pose: int, timeout_s: float) -> None:
    """Load the page on `object_id` in stable pose `pose` and wait for its mesh to show."""
    from selenium.webdriver.common.by import By
    from selenium.webdriver.support.ui import Select

    driver.get(f"{base_url}/")
    wait_until(driver, lambda d: body_data(d, "ready"), timeout_s, "the page to start")
    if body_data(driver, "ready") != "1":
        raise RuntimeError(f"the page failed to start: {page_errors(driver)}")
    objects = Select(driver.find_element(By.ID, "object-select"))
    if objects.first_selected_option.get_attribute("value") != object_id:
        objects.select_by_value(object_id)
    wait_until(
        driver,
        lambda d: body_data(d, "object") == object_id and body_data(d, "mesh") == "ready",
        timeout_s,
        f"the mesh of {object_id!r}",
    )
    poses = Select(driver.find_element(By.ID, "pose-select"))
    if poses.first_selected_option.get_attribute("value") != str(pose):
        poses.select_by_value(str(pose))


def sample_grasps(driver: Any, n: int, timeout_s: float, *, validate: bool = False) -> int:
    """Ask the page for `n` grasps and wait until they are listed and drawn; returns how many
    the list shows."""
    from selenium.webdriver.common.by import By

    field = driver.find_element(By.ID, "sample-n")
    field.clear()
    field.send_keys(str(n))
    box = driver.find_element(By.ID, "sample-validate")
    if box.is_selected() != validate:
        box.click()
    before = frames(driver)
    driver.find_element(By.ID, "sample-button").click()
    wait_until(
        driver,
        lambda d: body_data(d, "sampling") is None and body_data(d, "grasps") not in (None, "0"),
        timeout_s,
        f"{n} grasps",
    )
    wait_until(driver, lambda d: frames(d) > before, timeout_s, "the view to redraw")
    return len(driver.find_elements(By.CSS_SELECTOR, "#grasp-list tr.grasp-row"))


def page_errors(driver: Any) -> list[str]:
    """The problem messages the page shows."""
    shown = driver.execute_script(
        "return [...document.querySelectorAll('#errors .error')].map(e => [...e.childNodes]"
        ".filter(n => n.nodeName !== 'BUTTON').map(n => n.textContent).join('').trim())"
    )
    return [str(s) for s in shown]


def canvas_png(driver: Any) -> bytes:
    """The WebGL canvas as the screen shows it."""
    from selenium.webdriver.common.by import By

    png: bytes = driver.find_element(By.CSS_SELECTOR, "#view canvas").screenshot_as_png
    return png


@dataclass(frozen=True)
class ImageStats:
    """What a rendered picture holds: its size, how many colours, and the share of pixels
    that differ from its most common colour (the background)."""

    width: int
    height: int
    colors: int
    non_background_share: float


def image_stats(png: bytes) -> ImageStats:
    from PIL import Image

    image = Image.open(io.BytesIO(png)).convert("RGB")
    histogram = image.getcolors(maxcolors=image.width * image.height) or []
    total = image.width * image.height
    top = max(count for count, _ in histogram) if histogram else total
    return ImageStats(image.width, image.height, len(histogram), 1.0 - top / total)


def changed_share(png_a: bytes, png_b: bytes, threshold: int = 24) -> float:
    """Share of pixels whose colour differs by more than `threshold` (max over channels)."""
    from PIL import Image, ImageChops

    a = Image.open(io.BytesIO(png_a)).convert("RGB")
    b = Image.open(io.BytesIO(png_b)).convert("RGB").resize(a.size)
    # Max over channels, then a threshold: 255 where the pixel changed.
    channels = ImageChops.difference(a, b).split()
    diff = ImageChops.lighter(ImageChops.lighter(channels[0], channels[1]), channels[2])
    changed = diff.point(lambda v: 255 if v > threshold else 0).histogram()[255]
    return changed / (a.width * a.height)


# ------------------------------------------------------------------- a service to look at


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@contextmanager
def service_process(
    database_url: str,
    *,
    env: Mapping[str, str] | None = None,
    ready_timeout_s: float = 120.0,
    log_path: Path | None = None,
) -> Iterator[str]:
    """`python -m service` on a free loopback port over `database_url`; yields its base URL
    once `/readyz` answers 200, and stops it on exit."""
    port = free_port()
    child_env = {
        **os.environ,
        "HGG_DATABASE_URL": database_url,
        "HGG_HOST": "127.0.0.1",
        "HGG_PORT": str(port),
        **(env or {}),
    }
    base_url = f"http://127.0.0.1:{port}"
    with _log_sink(log_path) as sink:
        proc = subprocess.Popen(
            [sys.executable, "-m", "service"],
            cwd=REPO_ROOT,
            env=child_env,
            stdout=sink,
            stderr=subprocess.STDOUT,
        )
        try:
            _wait_ready(proc, base_url, ready_timeout_s, log_path)
            yield base_url
        finally:
            proc.terminate()
            try:
                proc.wait(timeout=15)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(timeout=15)


@contextmanager
def _log_sink(path: Path | None) -> Iterator[Any]:
    if path is None:
        yield subprocess.DEVNULL
        return
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("wb") as sink:
        yield sink


def _wait_ready(
    proc: subprocess.Popen[bytes], base_url: str, timeout_s: float, log_path: Path | None
) -> None:
    deadline = time.monotonic() + timeout_s
    last = "no answer"
    while time.monotonic() < deadline:
        code = proc.poll()
        if code is not None:
            tail = log_path.read_text(errors="replace")[-2000:] if log_path else ""
            raise RuntimeError(f"python -m service exited with {code} before ready:\n{tail}")
        try:
            response = httpx.get(f"{base_url}/readyz", timeout=2.0)
            if response.status_code == 200:
                return
            last = f"{response.status_code} {response.text[:200]}"
        except httpx.HTTPError as exc:
            last = type(exc).__name__
        time.sleep(0.25)
    raise TimeoutError(f"python -m service was not ready after {timeout_s:.0f} s: {last}")
