"""The console in a real browser (Debian's headless Chromium through selenium) during a live
simulated run: the page loads from the console alone; the map moves where the robots are; the
health table lists every service; the e-stop button latches the e-stop and the radio sends
every robot a stop within the TTL; a release without a login is refused and says so, a bad
login is refused and counted, and an operator's login releases it. The tests run in this
order on one live lab (conftest.py), each waiting for what it needs rather than sleeping."""

from __future__ import annotations

import io
import threading
import time
import urllib.error

import numpy as np
import pytest
from PIL import Image
from selenium.webdriver.support.ui import Select

from schemas.messages import EStop, RadioFrame, ServiceStatus
from tests.console.conftest import PEOPLE

TTL_S = 0.5  # the controller's commands' ttl_s: the radio stops a robot no later than this
ROBOTS = ("robot1", "robot2")
pytestmark = pytest.mark.usefixtures("live")


def wait_for(condition, timeout_s: float, what: str, every_s: float = 0.1):
    deadline = time.monotonic() + timeout_s
    while True:
        value = condition()
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"not within {timeout_s:g} s: {what}")
        time.sleep(every_s)


def text(browser, element_id: str) -> str:
    return browser.find_element("id", element_id).text


def press(browser, element_id: str, timeout_s: float = 15.0) -> str:
    """Click ``element_id`` and return the page's answer (its message line, cleared first)."""
    browser.execute_script("document.getElementById('message').textContent = ''")
    browser.find_element("id", element_id).click()
    return wait_for(lambda: text(browser, "message"), timeout_s, f"the page's answer to {element_id}")


def map_image(browser) -> np.ndarray:
    png = browser.find_element("id", "map").screenshot_as_png
    return np.asarray(Image.open(io.BytesIO(png)).convert("RGB"), dtype=np.int16)


class Frames:
    """The radio's frames as any client of the lab sees them."""

    def __init__(self, node) -> None:
        self.lock = threading.Lock()
        self.frames: list[tuple[float, RadioFrame]] = []
        self.engages: list[tuple[float, EStop]] = []
        node.subscribe("radio/*/sent", RadioFrame, self.on_frame)
        node.subscribe("estop", EStop, self.on_engage)

    def on_frame(self, msg: RadioFrame, _key: str) -> None:
        with self.lock:
            self.frames.append((time.time(), msg))

    def on_engage(self, msg: EStop, _key: str) -> None:
        with self.lock:
            self.engages.append((time.time(), msg))

    def since(self, t: float) -> list[RadioFrame]:
        with self.lock:
            return [m for at, m in self.frames if at >= t]


@pytest.fixture(scope="module")
def frames(live) -> Frames:
    return Frames(live.node)


@pytest.fixture(scope="module")
def page(live, browser):
    started = time.monotonic()
    browser.get(live.url + "/")
    wait_for(lambda: text(browser, "link") == "live", 30, "the page's WebSocket connected")
    return browser, time.monotonic() - started


def test_the_page_loads_from_the_console_alone(live, page):
    browser, load_s = page
    print(f"\npage loaded and live in {load_s:.2f} s")
    assert browser.title == "clusterbus lab console"
    wait_for(lambda: text(browser, "mode-name") not in ("", "—"), 30, "the controller's mode shown")
    resources = browser.execute_script("return performance.getEntriesByType('resource').map(e => e.name)")
    assert resources and all(r.startswith(live.url) for r in resources), resources
    for asset in ("/", "/console.js", "/console.css"):
        assert live.get(asset)  # over HTTPS, the console's certificate checked against the lab CA


def test_two_screenshots_a_second_apart_differ_where_the_robots_are(live, page, artifacts):
    browser, _ = page
    wait_for(lambda: text(browser, "mode-name") in ("approaching", "pushing"), 60, "the robots driving")
    before = map_image(browser)
    first = browser.execute_script("return frame.map.bodies")
    time.sleep(1.0)  # the interval the test is about, not a wait for a condition
    after = map_image(browser)
    second = browser.execute_script("return frame.map.bodies")
    (artifacts / "console.png").write_bytes(browser.get_screenshot_as_png())
    moved = np.abs(after - before).sum(axis=2) > 60
    assert moved.sum() > 20, "the map did not change in a second"
    # where the robots are drawn: the canvas's own transform, metres to pixels
    canvas = browser.execute_script("const c = document.getElementById('map'); return [c.width, c.height]")
    half_x, half_y = 6.5, 9.5
    margin = browser.execute_script("return frame.map.geofence_m") + 0.3
    scale = min(canvas[0] / (2 * (half_x + margin)), canvas[1] / (2 * (half_y + margin)))
    ys, xs = np.nonzero(moved)
    near = 0
    for robot in ROBOTS:
        for pose in (first[robot], second[robot]):
            px, py = canvas[0] / 2 + pose["x"] * scale, canvas[1] / 2 - pose["y"] * scale
            near += int(((np.abs(xs - px) < 0.6 * scale) & (np.abs(ys - py) < 0.6 * scale)).sum())
    assert near > 10, f"no change near the robots: {first} then {second}"
    assert any(abs(first[r]["x"] - second[r]["x"]) + abs(first[r]["y"] - second[r]["y"]) > 0.02 for r in ROBOTS)


def test_the_health_table_lists_every_service(live, page):
    browser, _ = page
    import schemas

    expected = set(schemas.services())
    up = {"router", "sim", "uwb", "force", "controller", "radio", "recorder", "console"}

    def rows():  # read in one script: the page redraws the table four times a second
        found = browser.execute_script(
            "return Array.from(document.querySelectorAll('#health tbody tr'))"
            ".map(r => [r.dataset.service, r.dataset.up, r.cells[2].textContent])")
        table = {name: (up, health) for name, up, health in found}
        return table if expected <= set(table) and all(table.get(n, ("",))[0] == "true" for n in up) else None

    table = wait_for(rows, 30, "every service in the health table, the lab's up")
    assert expected <= set(table), table
    assert all(table[n][1] in ("ok", "degraded") for n in up), table


def test_the_estop_button_latches_it_and_the_robots_stop_within_the_ttl(live, page, frames):
    browser, _ = page
    wait_for(lambda: any(m.reason == "command" and abs(m.v_m_s) > 0 for m in frames.since(time.time() - 0.5)), 30,
             "the radio driving a robot")
    # the press as the page sees it (WebDriver's click command itself takes ~0.2 s here before
    # the event fires); the page's clock is this machine's
    browser.execute_script("document.getElementById('estop').addEventListener('click', "
                           "() => { window.pressedAt = Date.now() / 1000; }, {capture: true})")
    asked = time.time()
    browser.find_element("id", "estop").click()
    pressed = wait_for(lambda: browser.execute_script("return window.pressedAt"), 5, "the click on the page")
    stops = {}

    def stopped():
        for m in frames.since(asked):
            if m.reason == "estop" and m.robot not in stops:
                stops[m.robot] = m.t - pressed
        return set(stops) == set(ROBOTS)

    wait_for(stopped, 5, "an e-stop frame to every robot", every_s=0.02)
    engaged_at = min(at for at, _m in frames.engages if at >= asked)
    print(f"\ne-stop: the press to the engage on the bus {(engaged_at - pressed) * 1000:.0f} ms, to the radio's stop frame "
          + ", ".join(f"{r} {s * 1000:.0f} ms" for r, s in sorted(stops.items()))
          + f" (WebDriver's click command {(pressed - asked) * 1000:.0f} ms before that)")
    assert all(s <= TTL_S for s in stops.values()), stops
    wait_for(lambda: browser.find_element("id", "estop-state").get_attribute("data-engaged") == "true", 5,
             "the page showing the latch engaged")
    assert "E-STOP ENGAGED" in text(browser, "estop-state")
    settled = time.time() + 0.2
    wait_for(lambda: time.time() > settled + 1.0, 3, "a second of frames")
    moving = [m for m in frames.since(settled) if m.v_m_s != 0 or m.omega_rad_s != 0]
    assert not moving, moving[:3]


def test_a_release_without_a_login_is_refused_and_says_so(live, page):
    browser, _ = page
    message = press(browser, "release")
    assert "refused" in message and "log in" in message, message
    assert browser.find_element("id", "estop-state").get_attribute("data-engaged") == "true"


def console_status(live) -> dict:
    (_key, status), = live.node.get("service/console/status", ServiceStatus, timeout=3.0)
    return status.detail


def test_a_bad_login_is_refused_and_counted(live, page):
    browser, _ = page
    before = console_status(live)["logins_refused"]
    browser.find_element("id", "login-name").send_keys("alice")
    browser.find_element("id", "login-password").send_keys("not her password")
    message = press(browser, "login")
    assert "bad name or password" in message
    # the page hears the refusal first; the status says it once the console's loop has counted it
    wait_for(lambda: console_status(live)["logins_refused"] == before + 1, 5, "the refusal counted in the status")
    assert console_status(live)["logins_refused"] == before + 1
    assert browser.find_element("id", "whoami").get_attribute("hidden") is not None


def test_an_operator_logs_in_and_releases_the_estop(live, page, frames):
    browser, _ = page
    browser.find_element("id", "login-name").clear()
    browser.find_element("id", "login-name").send_keys("alice")
    browser.find_element("id", "login-password").send_keys(PEOPLE["alice"][1])
    browser.find_element("id", "login").click()
    wait_for(lambda: "logged in as alice (operator)" in text(browser, "whoami-text"), 10, "the login shown")
    released_at = time.time()
    message = press(browser, "release")
    assert message.startswith("e-stop released; confirmed by"), message
    wait_for(lambda: browser.find_element("id", "estop-state").get_attribute("data-engaged") == "false", 5,
             "the page showing the latch released")
    wait_for(lambda: any(m.reason == "command" and m.v_m_s != 0 for m in frames.since(released_at)), 30,
             "the robots driving again")


def test_a_path_entered_wrong_gets_the_cli_s_error_on_the_page(live, page):
    browser, _ = page
    field = browser.find_element("id", "path-points")
    field.clear()
    field.send_keys("-6,-5")
    message = press(browser, "path")
    assert message == "path line: give at least two points, e.g. `lab path line -6,-5 6,-5`", message


def test_a_path_from_a_scenario_file_is_put_and_a_bad_file_refused(live, page, tmp_path):
    browser, _ = page
    Select(browser.find_element("id", "path-kind")).select_by_value("scenario")
    chooser = browser.find_element("id", "path-file")
    bad = tmp_path / "typo.toml"
    bad.write_text('base = "circle"\nduraton_s = 60\n')
    chooser.send_keys(str(bad))
    message = press(browser, "path")
    assert message.startswith("typo.toml: unknown field 'duraton_s'"), message
    same = tmp_path / "circle.toml"  # the path the lab runs already: the run goes on unchanged
    same.write_text('base = "circle"\n')
    chooser.clear()
    chooser.send_keys(str(same))
    message = press(browser, "path")
    assert message.startswith("path set: circle radius 2.5 m"), message
    Select(browser.find_element("id", "path-kind")).select_by_value("line")


def test_stopping_the_recording_lists_it_with_a_download_and_its_report(live, page):
    browser, _ = page
    message = press(browser, "record-stop")
    assert message.startswith("stopped sim-circle-"), message
    links = wait_for(lambda: browser.execute_script(
        "return Array.from(document.querySelectorAll('#recordings tbody tr')).filter(r => r.querySelector('a'))"
        ".map(r => [r.dataset.file, r.cells[2].textContent, r.cells[3].textContent, r.cells[5].textContent,"
        " Array.from(r.querySelectorAll('a')).map(a => a.getAttribute('href'))])"), 15, "a recording with its links")
    name, mb, seconds, lost, hrefs = links[0]
    print(f"\nrecording {name}: {mb} MB, {seconds} s, {lost} lost")
    assert float(mb) > 0 and float(seconds) > 5 and lost.isdigit()
    assert hrefs == [f"/recordings/{name}", f"/reports/{name}"]
    data = live.get(hrefs[0])
    assert data[:8] == b"\x89MCAP0\r\n" and len(data) == (live.tmp / "recordings" / name).stat().st_size
    report = live.get(hrefs[1], timeout=240).decode()
    assert "<h1>Run report: " in report and "data:image/png;base64," in report
    with pytest.raises(urllib.error.HTTPError) as err:
        live.get("/recordings/..%2Fpasswords")
    assert err.value.code == 404
