"""One live simulated lab with a console beside it, for every test of this directory that needs
one: `lab up --sim` (the real router and services as processes on loopback, secure), the
circle of experiment 2 run long enough that the robots keep pushing, and the console started
against the lab's router as `lab run console` would be, with a password file of an operator
and a viewer. A headless Chromium (Debian's, through its own chromedriver) opens its page.
"""

from __future__ import annotations

import dataclasses
import os
import signal
import ssl
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import pytest

from ops.client import person_bus
from ops.launcher import free_port, wait_for_port
from ops.registry import LAB_UP
from services.bus import Node
from services.console.auth import password_line
from services.identity import cert_path
from tests.load.live import lab_env

ROOT = Path(__file__).resolve().parents[2]
CHROMIUM, CHROMEDRIVER = Path("/usr/bin/chromium"), Path("/usr/bin/chromedriver")
PEOPLE = {"alice": ("operator", "alice's long password"), "victor": ("viewer", "victor's long password")}
STARTUP_S = 90.0  # a loaded machine: every service up and the console serving


@dataclasses.dataclass
class LiveConsole:
    url: str
    env: dict
    tmp: Path
    console: subprocess.Popen
    lab_log: Path
    console_log: Path
    node: Node  # the test's own view of the bus, as the operator

    def ssl_context(self) -> ssl.SSLContext:
        return ssl.create_default_context(cafile=str(cert_path(Path(self.env["LAB_CERTS_DIR"]), "ca")))

    def get(self, path: str, timeout: float = 5.0) -> bytes:
        with urllib.request.urlopen(self.url + path, context=self.ssl_context(), timeout=timeout) as r:
            return r.read()

    def logs(self) -> str:
        return self.console_log.read_text()[-4000:] + "\n--- lab ---\n" + self.lab_log.read_text()[-4000:]


def _stop(proc: subprocess.Popen, sig: int = signal.SIGINT, wait_s: float = 20.0) -> None:
    if proc.poll() is None:
        proc.send_signal(sig)
        try:
            proc.wait(wait_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def start_console(env: dict, log: Path, **extra: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "services.console"], env={**env, **extra}, cwd=ROOT,
                            stdout=open(log, "w"), stderr=subprocess.STDOUT)


def wait_serving(url: str, context: ssl.SSLContext, proc: subprocess.Popen, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while True:
        if proc.poll() is not None:
            raise RuntimeError(f"the console exited with status {proc.returncode}")
        try:
            with urllib.request.urlopen(url + "/api/me", context=context, timeout=2.0):
                return
        except OSError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.2)


@pytest.fixture(scope="package")
def live(tmp_path_factory) -> LiveConsole:
    tmp = tmp_path_factory.mktemp("console-live")
    port = free_port()
    env = lab_env(port, tmp)
    passwords = tmp / "passwords"
    passwords.write_text("".join(password_line(n, role, pw) + "\n" for n, (role, pw) in PEOPLE.items()))
    lab_log, console_log = tmp / "lab.log", tmp / "console.log"
    # the console under test is started here, with its password file; `lab up`'s own would answer
    # the same status key, and a get takes one merged reply from either. No Foxglove bridge: its
    # CPU is better left to the pages measured here.
    others = ",".join(name for name in LAB_UP if name not in ("console", "foxglove"))
    lab = subprocess.Popen([sys.executable, "-m", "ops.cli", "up", "--sim", "--scenario", "circle", "--duration", "1800",
                            "--port", str(port), "--seed", "3", "--forever", "--no-figures", "--quiet", "--only", others],
                           env=env, cwd=ROOT, stdout=open(lab_log, "w"), stderr=subprocess.STDOUT)
    console = None
    try:
        wait_for_port(port, 20.0, lab)
        web_port = free_port()
        console = start_console(env, console_log, CONSOLE_PORT=str(web_port), CONSOLE_PASSWORDS=str(passwords))
        url = f"https://127.0.0.1:{web_port}"
        ca = ssl.create_default_context(cafile=str(cert_path(Path(env["LAB_CERTS_DIR"]), "ca")))
        wait_serving(url, ca, console, STARTUP_S)
        with Node("console-test", person_bus(env), announce=False, handle_signals=False, connect_timeout_s=10) as node:
            yield LiveConsole(url, env, tmp, console, lab_log, console_log, node)
    finally:
        if console is not None:
            _stop(console, signal.SIGTERM)
        _stop(lab)


@pytest.fixture(scope="module")  # closed before the push tests measure pages of their own
def browser():
    if not (CHROMIUM.exists() and CHROMEDRIVER.exists()):
        pytest.skip("needs Debian's chromium and chromium-driver (apt-get install chromium chromium-driver; .ci/run does)")
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    opts = webdriver.ChromeOptions()
    opts.binary_location = str(CHROMIUM)
    for arg in ("--headless=new", "--no-sandbox", "--disable-gpu", "--window-size=1600,1300", "--ignore-certificate-errors"):
        opts.add_argument(arg)
    driver = webdriver.Chrome(service=Service(str(CHROMEDRIVER)), options=opts)
    driver.set_page_load_timeout(30)
    yield driver
    driver.quit()


@pytest.fixture(scope="package")
def artifacts() -> Path:
    out = Path(os.environ.get("CONSOLE_TEST_ARTIFACTS", ROOT / "out" / "console-test"))
    out.mkdir(parents=True, exist_ok=True)
    return out
