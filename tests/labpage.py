"""The prompt lab's page under test: the tiny random model, three stored runs of it, `cookstate lab` serving
them in its own process, and Debian's Chromium driven through Playwright (fixtures for tests/test_lab*.py)."""

from __future__ import annotations

import http.client
import json
import re
import subprocess
import sys
import urllib.parse
from pathlib import Path

import pytest
from conftest import _write_checkpoint, cli, cli_in_process, make_video

from cookstate.runtime.towers.prompts import PromptPair

CHROMIUM = "/usr/bin/chromium"
REGIONS = ["--region", "entire=20,10,280,220", "--region", "contents=100,70,120,100"]
CANDIDATES = """
[boil]
plain = { positive = "Boiling water", negative = "Still water" }
rolling = { positive = "Water at a rolling boil", negative = "Calm water in a pot" }
[butter]
b = { positive = "Melted liquid butter", negative = "Unmelted solid butter" }
"""
POSITIVE, NEGATIVE = "Bubbles rise through the water", "The water lies flat and still"


@pytest.fixture(scope="module")
def lab_model(tmp_path_factory, tiny_config):
    """The tiny model with its weights left as initialised (logit scale 1/0.07): the exporter marks it random,
    as every model here is, so the page must say so."""
    checkpoint = _write_checkpoint("cookstate-tiny", tmp_path_factory.mktemp("ckpt") / "random.safetensors", seed=7)
    out = tmp_path_factory.mktemp("models") / "tiny-random"
    result = cli_in_process("export", "--model-config", tiny_config, "--checkpoint", checkpoint, "--out", out)
    assert result.returncode == 0, result.stderr
    assert json.loads((out / "manifest.json").read_text())["semantic"] is False
    return out


@pytest.fixture(scope="module")
def lab_runs(tmp_path_factory, lab_model):
    """Three stored runs of the random tiny model: the reference and two others, of different lengths."""
    folder = tmp_path_factory.mktemp("labruns")
    runs = []
    for name, seconds, seed in (("reference", 3.0, 3), ("second", 2.0, 4), ("third", 4.0, 5)):
        video = make_video(folder / f"{name}.avi", seconds=seconds, fps=30, seed=seed)
        out = folder / name
        result = cli_in_process("run", lab_model, video, *REGIONS, "--prompt", "vaporization:b", "--out", out)
        assert result.returncode == 0, result.stderr
        runs.append(out)
    candidates = folder / "candidates.toml"
    candidates.write_text(CANDIDATES)
    return runs, candidates


class LabServer:
    """`cookstate lab ... --port 0` in its own process; the URL is read from the line it prints."""

    def __init__(self, args: list, env: dict | None = None, cwd: Path | None = None):
        code = f"import sys\nfrom cookstate.cli import main\nsys.exit(main({list(map(str, args))!r}))"
        self.process = subprocess.Popen(
            [sys.executable, "-c", code], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, cwd=cwd
        )
        for line in self.process.stdout:
            found = re.search(r"serving (http://\S+)", line)
            if found:
                self.url = found.group(1)
                break
        else:
            raise AssertionError(f"cookstate lab did not start: {self.process.stderr.read()}")
        parsed = urllib.parse.urlsplit(self.url)
        self.host, self.port = parsed.hostname, parsed.port
        self.token = urllib.parse.parse_qs(parsed.query).get("token", [None])[0]

    def request(self, method: str, path: str, body: bytes | None = None, headers: dict | None = None):
        connection = http.client.HTTPConnection("127.0.0.1", self.port, timeout=30)
        try:
            connection.request(method, path, body=body, headers=headers or {})
            response = connection.getresponse()
            return response.status, response.read(), dict(response.getheaders())
        finally:
            connection.close()

    def post(self, path: str, data: dict, headers: dict | None = None):
        return self.request(
            "POST", path, json.dumps(data).encode(), {"content-type": "application/json", **(headers or {})}
        )

    def stop(self) -> tuple[int, str]:
        """SIGTERM, as systemd or a terminal's close sends it: the exit status and what it printed."""
        self.process.terminate()
        self.process.wait(timeout=20)
        return self.process.returncode, self.process.stderr.read()


@pytest.fixture(scope="module")
def lab_out(tmp_path_factory):
    return tmp_path_factory.mktemp("labout")


@pytest.fixture(scope="module")
def server(lab_runs, lab_model, lab_out):
    runs, candidates = lab_runs
    lab = LabServer(["lab", *runs, "--model", lab_model, "--prompts", candidates, "--out", lab_out, "--port", "0"])
    yield lab
    lab.stop()


@pytest.fixture(scope="module")
def browser():
    if not Path(CHROMIUM).exists():
        pytest.fail(f"{CHROMIUM} is missing: apt-get install chromium (.ci/run installs it)")
    from playwright.sync_api import sync_playwright

    with sync_playwright() as playwright:
        chromium = playwright.chromium.launch(executable_path=CHROMIUM, args=["--no-sandbox"])
        yield chromium
        chromium.close()


@pytest.fixture
def page(browser, server):
    context = browser.new_context(viewport={"width": 1400, "height": 1200})
    page = context.new_page()
    errors = []
    page.on("pageerror", lambda error: errors.append(str(error)))
    page.goto(server.url)
    page.wait_for_selector("body[data-ready=true]")
    yield page
    context.close()
    assert not errors, errors


def add_pair(page, positive: str = POSITIVE, negative: str = NEGATIVE) -> str:
    page.get_by_test_id("positive").fill(positive)
    page.get_by_test_id("negative").fill(negative)
    page.get_by_test_id("add").click()
    label = PromptPair.adhoc(positive, negative).name
    page.wait_for_selector(f'[data-testid=timing][data-prompt="{label}"]')  # drawn and painted, timed
    return label


def rescored(run: Path, out: Path, positive: str = POSITIVE, negative: str = NEGATIVE) -> Path:
    result = cli("rescore", run, "--positive", positive, "--negative", negative, "--out", out)
    assert result.returncode == 0, result.stderr
    return out / "series.csv"


def click_reference_at(page, fraction: float) -> float:
    """Clicks the reference's chart at a fraction of its width; returns the time the `at` field then holds."""
    over = page.locator('[data-testid=recording][data-index="0"] .u-over')
    box = over.bounding_box()
    over.click(position={"x": box["width"] * fraction, "y": box["height"] / 2})
    page.wait_for_function("document.getElementById('threshold').dataset.value !== ''")
    return float(page.get_by_test_id("at").input_value())
