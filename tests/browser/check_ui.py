"""The MLflow UI in a real browser: `make ui-check`.

Builds a store with two short training runs (MASK, K = 4, Hallway Group, seeds 1 and 2, four greedy tests
each), starts the real ``mask ui`` on a free loopback port, opens the experiment link that ``mask ui`` prints in
headless Chromium (driven by Playwright, the system's Chromium binary), and asserts from the rendered page:

1. the runs table lists both runs, and the page is not MLflow's GenAI onboarding ("Send your first trace");
2. the chart view has a chart of ``test/win_group_mean`` with one drawn line per run.

Then it sends SIGTERM to ``mask ui`` and asserts that the server (its whole process group) is gone. The
screenshot of the chart view is written to ``--out`` (default ``runs/ui-check/ui_runs_chart.png``).

Without a Chromium binary (``apt-get install chromium``; or set ``MASK_CHROMIUM``) the check prints why it is
skipped and exits 0; any failed assertion exits 1.
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

RUN_NAMES = ("mask-k4-hallway_group-s1", "mask-k4-hallway_group-s2")
METRIC = "test/win_group_mean"
EXPERIMENT = "uicheck"


def chromium() -> str | None:
    for name in (os.environ.get("MASK_CHROMIUM"), "chromium", "chromium-browser", "google-chrome"):
        if name and (path := shutil.which(name)):
            return path
    return None


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def make_runs(home: Path) -> None:
    """Two tiny MASK runs in their own store (a child process, so this one keeps no MLflow state)."""
    code = (
        "from mask.config import resolve\nfrom mask.tracked_run import train\n"
        "for seed in (1, 2):\n"
        "    cfg = resolve({'algo': 'mask', 'env': 'hallway_group', 'k': 4, 'seed': seed, 't_max': 400,\n"
        "                   'batch_size': 2, 'buffer_size': 20, 'test_interval': 100, 'test_episodes': 2,\n"
        "                   'log_interval': 100, 'checkpoint_interval': 10_000})\n"
        f"    train(cfg, experiment={EXPERIMENT!r}, tags={{'mask.series': 'MASK (K=4)'}})\n"
    )
    subprocess.run(
        [sys.executable, "-c", code],
        check=True,
        env={**os.environ, "MASK_HOME": str(home)},
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )


def wait_http(url: str, timeout: float = 180.0) -> None:
    deadline = time.time() + timeout
    while time.time() < deadline:
        try:
            with urllib.request.urlopen(url, timeout=5) as r:
                if r.status == 200:
                    return
        except OSError:
            time.sleep(1)
    raise AssertionError(f"mask ui did not answer at {url} within {timeout:.0f} s")


def port_open(port: int) -> bool:
    with socket.socket() as s:
        s.settimeout(1)
        return s.connect_ex(("127.0.0.1", port)) == 0


def check(browser: str, out: Path) -> list[str]:
    from playwright.sync_api import sync_playwright

    failures: list[str] = []
    home = Path(tempfile.mkdtemp(prefix="mask-ui-check-"))
    print(f"ui-check: two training runs in {home} ...", flush=True)
    make_runs(home)
    port = free_port()
    log = (home / "ui.log").open("w+")
    ui = subprocess.Popen(
        [sys.executable, "-m", "mask.cli", "ui", "--port", str(port)],
        stdout=log,
        stderr=subprocess.STDOUT,
        env={**os.environ, "MASK_HOME": str(home)},
    )
    try:
        wait_http(f"http://127.0.0.1:{port}/")
        log.seek(0)
        printed = log.read()
        links = re.findall(rf"{EXPERIMENT} \(2 runs\): (http://\S+)", printed)
        if not links:
            return [f"mask ui did not print a link to the {EXPERIMENT} experiment:\n{printed[-2000:]}"]
        url = links[0]
        print(f"ui-check: mask ui on port {port}; opening {url}", flush=True)
        with sync_playwright() as p:
            b = p.chromium.launch(
                executable_path=browser, headless=True, args=["--no-sandbox", "--disable-gpu"]
            )
            page = b.new_page(viewport={"width": 1400, "height": 1000})
            page.goto(url, timeout=120_000)
            try:
                for name in RUN_NAMES:
                    page.get_by_text(name).first.wait_for(timeout=90_000)
            except Exception as exc:  # noqa: BLE001 - reported as a failed check
                failures.append(f"the runs table does not list {RUN_NAMES}: {type(exc).__name__}")
            body = page.inner_text("body")
            if "Send your first trace" in body:
                failures.append("the experiment link opens MLflow's GenAI onboarding, not the runs table")
            page.goto(url + "&compareRunsMode=CHART", timeout=120_000)
            search = page.get_by_placeholder("Search metric charts")
            search.wait_for(timeout=90_000)
            page.locator(".js-plotly-plot").first.wait_for(state="attached", timeout=90_000)  # charts loaded
            query = METRIC.split("/", 1)[1]
            one_chart = (
                "([q, n]) => { const box = document.querySelector('input[placeholder=\"Search metric charts\"]');"
                " const plots = document.querySelectorAll('.js-plotly-plot');"
                " return box && box.value === q && plots.length === 1 &&"
                " plots[0].querySelectorAll('.scatterlayer .trace').length >= n; }"
            )
            try:
                for _ in range(3):  # the chart view may re-render and drop the first keystrokes
                    search.fill(query)
                    try:
                        page.wait_for_function(one_chart, arg=[query, len(RUN_NAMES)], timeout=30_000)
                        break
                    except Exception as exc:  # noqa: BLE001
                        print(
                            f"ui-check: the search has not left one chart yet ({type(exc).__name__}); again"
                        )
                else:
                    raise TimeoutError("the chart search never left one chart")
            except Exception as exc:  # noqa: BLE001
                failures.append(f"no drawn chart of {METRIC} with a line per run: {exc}")
            chart = page.locator(".js-plotly-plot")
            if page.get_by_text(METRIC, exact=True).count() == 0:
                failures.append(f"no chart titled {METRIC} in the chart view")
            lines = page.locator(".scatterlayer .trace").count()
            out.mkdir(parents=True, exist_ok=True)
            shot = out / "ui_runs_chart.png"
            page.screenshot(path=str(shot))
            print(f"ui-check: chart view has {chart.count()} chart(s), {lines} line(s); screenshot {shot}")
            b.close()
    finally:
        ui.send_signal(signal.SIGTERM)  # what a supervisor sends: the server and its workers must go
        try:
            ui.wait(timeout=30)
        except subprocess.TimeoutExpired:
            failures.append("mask ui did not exit within 30 s of SIGTERM")
            ui.kill()
        deadline = time.time() + 30
        while port_open(port) and time.time() < deadline:
            time.sleep(0.5)
        if port_open(port):
            failures.append(f"after SIGTERM to mask ui something still serves port {port}")
        log.close()
        shutil.rmtree(home, ignore_errors=True)
    return failures


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, default=Path("runs/ui-check"), help="where the screenshot goes")
    args = ap.parse_args(argv)
    browser = chromium()
    if browser is None:
        print("ui-check skipped: no Chromium binary (apt-get install chromium, or set MASK_CHROMIUM)")
        return 0
    try:
        import playwright  # noqa: F401
    except ImportError:
        print(
            "ui-check: playwright is not installed: pip install -e '.[browser]' (make ui-check does it)",
            file=sys.stderr,
        )
        return 2
    failures = check(browser, args.out)
    for f in failures:
        print(f"ui-check FAILED: {f}", file=sys.stderr)
    if not failures:
        print(
            "ui-check passed: runs table and test/win_group_mean chart rendered; mask ui stopped on SIGTERM"
        )
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
