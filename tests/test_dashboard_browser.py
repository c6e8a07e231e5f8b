"""`pointd dashboard` in a real browser: Debian's Chromium, headless, driven by Selenium.

A simulated session (`pointd sim study3d --config --bus`) with logins (`[bus.security]
credentials`, one operator) publishes on the bus; `pointd dashboard` reads it through the
client; Chromium loads the page. Robots must move on the map, events must appear, and the
emergency stop must stop the robots for the operator and be refused for a viewer (by the
page and by the server). CI installs `chromium` and `chromium-driver` (.ci/run).
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest

from pointd.client import Client
from tests.test_bus_schema import free_port, sim_config
from tests.test_bus_schema import wait_for as _wait_for

REPO = Path(__file__).resolve().parents[1]
CHROMIUM = "/usr/bin/chromium"
DRIVER = shutil.which("chromedriver") or "/usr/bin/chromedriver"
ACCOUNTS = {"olga": "op-pass", "victor": "view-pass"}  # olga operates, victor watches
FLAGS = (
    "--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
    "--disable-component-update", "--disable-sync", "--no-first-run", "--window-size=1400,1000",
)  # fmt: skip

webdriver = pytest.importorskip("selenium.webdriver", reason="selenium is in the test extra")
if not (os.access(CHROMIUM, os.X_OK) and os.access(DRIVER, os.X_OK)):
    if os.environ.get("CI"):  # CI installs them: missing there is a failure, not a skip
        pytest.fail(f"CI must have {CHROMIUM} and {DRIVER} (.ci/run installs them)", pytrace=False)
    pytest.skip(
        f"Chromium or chromedriver missing ({CHROMIUM}, {DRIVER}): apt-get install chromium "
        "chromium-driver (.ci/run does)",
        allow_module_level=True,
    )
from selenium.common.exceptions import (  # noqa: E402
    NoSuchElementException,
    StaleElementReferenceException,
)
from selenium.webdriver.chrome.service import Service  # noqa: E402
from selenium.webdriver.common.by import By  # noqa: E402


def wait_for(predicate, timeout: float, what: str) -> None:
    """wait_for on the page: an element not there yet, or replaced by a page load between
    finding it and reading it, counts as "not yet"."""

    def ready() -> object:
        try:
            return predicate()
        except (NoSuchElementException, StaleElementReferenceException):
            return False

    _wait_for(ready, timeout, what)


def start(argv: list[str], env: dict, log: Path) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "pointd", *argv],
        cwd=REPO,
        env=env,
        stdout=log.open("w"),
        stderr=subprocess.STDOUT,
    )


def stop(proc: subprocess.Popen) -> None:
    proc.terminate()
    try:
        proc.wait(20)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


@pytest.fixture(scope="module")
def site(tmp_path_factory):
    """The simulated session, the dashboard on a free port, and how to log in."""
    tmp = tmp_path_factory.mktemp("dashboard")
    (tmp / "credentials.txt").write_text("".join(f"{u}:{p}\n" for u, p in ACCOUNTS.items()))
    security = f'credentials = "{tmp / "credentials.txt"}"\noperators = ["olga"]\n'
    # this tests the page, not the engine under load: a stalled simulated IMU must not make
    # the robot hold for the rest of the test on a busy machine
    security += "\n[safety]\nstale_timeout_s = 1.0\n"
    cfg = sim_config(tmp, free_port(), security)
    env = {
        **os.environ,
        "PYTHONPATH": str(REPO),
        "POINTD_USER": "victor",
        "POINTD_PASSWORD": ACCOUNTS["victor"],
    }
    sim = start(["sim", "study3d", "--config", str(cfg), "--bus"], env, tmp / "sim.log")
    port = free_port()
    dash = None
    try:

        def on_bus() -> bool:
            try:
                with Client.from_config(cfg, user="victor", password=ACCOUNTS["victor"]) as c:
                    return bool(c.nodes())
            except Exception:
                return False

        wait_for(on_bus, 60, "the simulated session on the bus")
        dash = start(
            ["dashboard", "--config", str(cfg), "--port", str(port)], env, tmp / "dash.log"
        )
        yield f"http://127.0.0.1:{port}", tmp
    finally:
        for proc in (dash, sim):
            if proc is not None:
                stop(proc)


@pytest.fixture(scope="module")
def browser():
    opts = webdriver.ChromeOptions()
    opts.binary_location = CHROMIUM
    profile = tempfile.mkdtemp(prefix="chromium-")
    for flag in (*FLAGS, f"--user-data-dir={profile}"):
        opts.add_argument(flag)
    driver = webdriver.Chrome(service=Service(DRIVER), options=opts)
    driver.set_page_load_timeout(60)
    yield driver
    driver.quit()
    shutil.rmtree(profile, ignore_errors=True)


def login(driver, url: str, user: str) -> None:
    driver.delete_all_cookies()
    deadline = time.monotonic() + 30
    while True:  # the dashboard may still be starting
        try:
            driver.get(url + "/login")
            break
        except Exception:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.5)
    driver.find_element(By.ID, "user").send_keys(user)
    driver.find_element(By.ID, "password").send_keys(ACCOUNTS[user])
    driver.find_element(By.ID, "submit").click()
    wait_for(lambda: driver.find_elements(By.ID, "map"), 20, f"the map after {user} logs in")
    wait_for(lambda: "live" == driver.find_element(By.ID, "conn").text, 20, "the live stream")


# The page redraws ten times a second: read it in one script, never through held elements.


def robot_xy(driver, name: str) -> tuple[float, float] | None:
    """Where the map draws robot `name` (SVG coordinates), None if it is not drawn."""
    xy = driver.execute_script(
        "const c = document.querySelector(`circle.robot[data-robot='${arguments[0]}']`);"
        "return c ? [+c.getAttribute('cx'), +c.getAttribute('cy')] : null;",
        name,
    )
    return None if xy is None else (xy[0], xy[1])


def robot_row(driver, name: str) -> list[str]:
    """The cells of robot `name`'s row in the robots table ([] if none)."""
    return driver.execute_script(
        "const r = document.querySelector(`#robots tr[data-name='${arguments[0]}']`);"
        "return r ? [...r.cells].map(c => c.textContent) : [];",
        name,
    )


def count(driver, selector: str) -> int:
    return driver.execute_script("return document.querySelectorAll(arguments[0]).length;", selector)


def test_a_wrong_password_is_refused(site, browser):
    url, _ = site
    browser.delete_all_cookies()
    wait_for(lambda: _get(browser, url + "/login"), 30, "the login page")
    browser.find_element(By.ID, "user").send_keys("olga")
    browser.find_element(By.ID, "password").send_keys("guess")
    browser.find_element(By.ID, "submit").click()
    wait_for(lambda: browser.find_element(By.ID, "failed").is_displayed(), 10, "the failure note")
    browser.get(url + "/")
    assert browser.current_url.endswith("/login")


def _get(driver, url: str) -> bool:
    try:
        driver.get(url)
        return True
    except Exception:
        return False


def test_viewer_sees_robots_move_and_events_but_cannot_stop_them(site, browser):
    url, _ = site
    login(browser, url, "victor")
    assert "victor (viewer)" in browser.find_element(By.ID, "who").text
    wait_for(lambda: robot_xy(browser, "sim1") is not None, 30, "sim1 on the map")
    start_xy = robot_xy(browser, "sim1")
    wait_for(
        lambda: (
            (p := robot_xy(browser, "sim1"))
            and abs(p[0] - start_xy[0]) + abs(p[1] - start_xy[1]) > 0.3
        ),
        90,  # generous: on a loaded machine the simulated IMU can go stale and the robot hold
        "sim1 to move on the map",
    )
    assert count(browser, "#trails polyline") >= 1
    wait_for(lambda: count(browser, '#events li[data-kind="engaged"]'), 30, "an event")
    button = browser.find_element(By.ID, "estop")
    assert not button.is_enabled()
    # the server refuses too, whatever the page does
    reply = browser.execute_async_script(
        "const done = arguments[0];"
        "fetch('/api/estop', {method: 'POST', headers: {'Content-Type': 'application/json'}, body: '{}'})"
        ".then(r => r.json().then(b => done([r.status, b])));"
    )
    assert reply[0] == 403 and "victor is a viewer" in reply[1]["error"], reply
    time.sleep(0.5)  # let any (wrong) stop show up before looking
    assert robot_row(browser, "sim1")[1] != "emergency"
    assert count(browser, '#events li[data-kind="emergency_stop"]') == 0


def test_operator_stops_the_robots(site, browser):
    url, _ = site
    login(browser, url, "olga")
    assert "olga (operator)" in browser.find_element(By.ID, "who").text
    wait_for(lambda: robot_row(browser, "sim1")[2:3] == ["flying"], 30, "sim1 flying")
    button = browser.find_element(By.ID, "estop")
    assert button.is_enabled()
    button.click()
    wait_for(
        lambda: "stopped: sim1, sim2" in browser.find_element(By.ID, "estop-result").text,
        20,
        "the estop reply",
    )
    for name in ("sim1", "sim2"):
        wait_for(
            lambda n=name: robot_row(browser, n)[1:2] == ["emergency"], 20, f"{name} in emergency"
        )
    wait_for(
        lambda: count(browser, '#events li[data-kind="emergency_stop"]') == 2, 20, "the events"
    )
    wait_for(lambda: robot_row(browser, "sim1")[2:3] != ["flying"], 20, "sim1's motors off")
    if os.environ.get("POINTD_DASHBOARD_SCREENSHOT"):
        browser.save_screenshot(os.environ["POINTD_DASHBOARD_SCREENSHOT"])
