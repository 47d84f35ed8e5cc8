"""The live web view in a real headless browser, on one short real loopback fleet.

Debian's ``chromium`` driven by Playwright (``.ci/run`` installs chromium where it can;
``PFLEET_CHROMIUM`` names another binary). One ``pfleet loopback --web`` run (mission 1,
2 agents, no scheduled dropout) is shared, in this order: the base station's page
loads, shows the vehicles, updates at >= 2 Hz, and a click on "Dropout all links for
4 s" gives acknowledged link commands; ``pfleet view`` shows the fleet read-only; a
real outage (a1's process stopped for 5 s) shows apart from emulated link loss; when
the run is stopped (Ctrl-C: the summary is still written), the click is a link-loss
window in its summary.json and the outage a real one.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import pytest

from sim.loopback import free_port

CHROMIUM = (os.environ.get("PFLEET_CHROMIUM") or shutil.which("chromium")
            or shutil.which("chromium-browser"))
pytestmark = [
    pytest.mark.integration,
    pytest.mark.skipif(CHROMIUM is None, reason="no chromium on this machine (Debian: "
                       "apt-get install chromium; .ci/run does it as root)"),
]
sync_api = pytest.importorskip("playwright.sync_api",
                               reason="playwright not installed (pip install -e '.[dev]')")

ROOT = Path(__file__).resolve().parents[1]
#: an upper bound: the last test stops the fleet with Ctrl-C once the others are done
#: (as long as they need: ~12 s on an idle machine, much longer on a loaded one)
DURATION_S = 180.0
DROPOUT_S = 4
OUTAGE_S = 5  # a1 stopped: a real outage (test_a_real_outage_shows_apart_from_...)


def _get(url: str) -> int:
    try:
        with urllib.request.urlopen(url, timeout=2) as r:
            return r.status
    except OSError:
        return 0


def _wait(pred, timeout: float, what: str) -> None:
    end = time.time() + timeout
    while time.time() < end:
        if pred():
            return
        time.sleep(0.2)
    raise AssertionError(f"timed out waiting for {what}")


@pytest.fixture(scope="module")
def fleet(tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("web") / "run"
    port = free_port()
    proc = subprocess.Popen(
        [sys.executable, "-m", "pfleet_cli", "loopback", "--mission", "1", "--agents", "2",
         "--duration", str(DURATION_S), "--run-dir", str(run_dir), "--web",
         f"127.0.0.1:{port}", "--view", "plain", "--dropout-schedule", "none",
         "--particles", "300"], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
        text=True)
    url = f"http://127.0.0.1:{port}/"
    try:
        _wait(lambda: _get(url) == 200 or proc.poll() is not None, 30, "the web view")
        assert proc.poll() is None, proc.communicate()[0]
        yield proc, run_dir, url, {}
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
            try:
                proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                proc.kill()


@pytest.fixture(scope="module")
def browser():
    with sync_api.sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, args=["--no-sandbox"])
        yield b
        b.close()


def _rows(page, table: str) -> list[dict[str, str]]:
    return page.eval_on_selector_all(
        f"#{table} tbody tr", "rs => rs.map(r => ({...r.dataset, text: r.innerText}))")


def test_base_station_page_shows_updates_and_drops_links(fleet, browser):
    _, _, url, _ = fleet
    page = browser.new_page(viewport={"width": 1400, "height": 900})
    errors: list[str] = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.on("requestfailed", lambda r: errors.append(f"{r.method} {r.url}: {r.failure}"))
    page.goto(url)
    # the vehicles, heard (mode from the autopilot), and their estimates
    page.wait_for_selector("#vehicles tr[data-vehicle=a2] >> text=AUTO", timeout=15_000)
    assert {r["vehicle"] for r in _rows(page, "vehicles")} == {"a1", "a2", "t"}
    page.wait_for_selector("#estimates tr[data-agent=a1]", timeout=15_000)
    # an alert the snapshot carries (what the tty view marks "!!") shows in the header
    shown = page.evaluate("""() => {
        snap = {...snap, alerts: ["!! a2 identity: another process publishes as a2"]};
        render();
        const a = document.querySelector('#alerts');
        return [a.hidden, a.textContent, a.className]; }""")
    assert shown == [False, "a2 identity: another process publishes as a2", "warn"], shown
    # updates: the snapshot counter moves. The rate itself (4 Hz) is the hook's schedule,
    # tested on a simulated clock in test_webview.py: here a CPU-starved machine may
    # deliver fewer, so only "it updates" is asserted (>= 2 new snapshots in 3 s).
    seq0 = int(page.inner_text("#seq"))
    time.sleep(3.0)
    seq1 = int(page.inner_text("#seq"))
    assert seq1 - seq0 >= 2, (seq0, seq1)
    print(f"web view: {(seq1 - seq0) / 3.0:.1f} snapshots/s in the browser")
    # dropout: the control's accessible name says what it does
    page.fill("#ctl-secs", str(DROPOUT_S))
    t_click = time.time()
    page.get_by_role("button", name=f"Dropout all links for {DROPOUT_S} s").click()
    try:  # acks within a second on an idle machine; a loaded one (8 helpers) is slower
        page.wait_for_function(
            """() => [...document.querySelectorAll('#commands tbody tr')].filter(r =>
                 r.innerText.includes('link dropout *') && r.dataset.state === 'acked'
               ).length == 2""", timeout=15_000)
    except sync_api.TimeoutError:
        raise AssertionError((page.inner_text("#ctl-reply"), errors, _rows(page, "commands"),
                              page.inner_text("#events"))) from None
    assert "LINK LOSS" in page.inner_text("#linkstate")
    assert "sent: dropout on * for 4 s" in page.inner_text("#ctl-reply")
    assert page.locator("#links td.lossy").count() == 2  # a1>a2 and a2>a1 carry the rule
    # choosing one link (a click on its matrix cell) names it in the control
    page.get_by_label("link a1 to a2").click()
    assert page.get_by_role("button", name=f"Dropout a1>a2 for {DROPOUT_S} s").is_visible()
    assert not errors, errors
    page.close()
    fleet[3]["t_click"] = t_click


def test_pfleet_view_is_read_only(fleet, browser):
    _, run_dir, _, _ = fleet
    port = free_port()
    view = subprocess.Popen([sys.executable, "-m", "pfleet_cli", "view", "--run-dir",
                             str(run_dir), "--web", f"127.0.0.1:{port}", "--no-multicast-scouting"],
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    url = f"http://127.0.0.1:{port}/"
    try:
        _wait(lambda: _get(url) == 200 or view.poll() is not None, 20, "pfleet view")
        assert view.poll() is None, view.communicate()[0]
        page = browser.new_page()
        page.goto(url)
        page.wait_for_selector("#vehicles tr[data-vehicle=t] >> text=AUTO", timeout=15_000)
        assert {r["vehicle"] for r in _rows(page, "vehicles")} == {"a1", "a2", "t"}
        assert page.is_visible("#readonly") and not page.is_visible("#btn-dropout")
        status = page.evaluate("""async () => (await fetch('/api/control', {method: 'POST',
            headers: {'Content-Type': 'application/json'},
            body: JSON.stringify({action: 'dropout', links: ['*'], seconds: 5})})).status""")
        assert status == 403
        page.close()
    finally:
        view.send_signal(signal.SIGTERM)
        out = view.communicate(timeout=10)[0]
    assert view.returncode == 0, out


def test_a_real_outage_shows_apart_from_emulated_link_loss(fleet, browser):
    """a1's process stopped (SIGSTOP, its pid from RUN_DIR/fleet.json) for OUTAGE_S: a2
    hears nothing from it, a real outage, which the page shows on its own status line
    and as an outlined OUT cell, not as the shaded link loss of a commanded window."""
    _, run_dir, url, shared = fleet
    t_click = shared.get("t_click", 0.0)
    time.sleep(max(0.0, t_click + DROPOUT_S + 0.5 - time.time()))  # the window is over
    pid = json.loads((run_dir / "fleet.json").read_text())["processes"]["a1"]["pid"]
    page = browser.new_page(viewport={"width": 1400, "height": 900})
    page.goto(url)
    page.wait_for_selector("#vehicles tr[data-vehicle=a1]", timeout=15_000)
    no_a1 = "() => !document.querySelector('#realstate').textContent.includes('a1>a2')"
    page.wait_for_function(no_a1, timeout=10_000)  # (a loaded machine may show others)
    t_stop = time.time()
    os.kill(pid, signal.SIGSTOP)
    try:  # a2: silence after 1 s, reported in its next 1 Hz Health
        page.wait_for_selector("#realstate >> text=a1>a2", timeout=OUTAGE_S * 1000)
        cell = page.get_by_label("link a1 to a2")
        assert "OUT" in cell.inner_text() and "real" in cell.get_attribute("class")
        assert "lossy" not in cell.get_attribute("class")  # nothing commanded
        assert page.inner_text("#linkstate") == "links: nominal"
    finally:
        time.sleep(max(0.0, t_stop + OUTAGE_S - time.time()))
        os.kill(pid, signal.SIGCONT)
    page.wait_for_function(no_a1, timeout=30_000)  # back (slow on a starved machine)
    page.close()
    shared["t_stop"] = t_stop


def test_the_click_is_a_link_loss_window_in_the_summary(fleet):
    proc, run_dir, _, shared = fleet
    assert "t_click" in shared, "the page test did not click"
    t_click = shared["t_click"]
    time.sleep(max(0.0, t_click + DROPOUT_S + 1.0 - time.time()))  # the window is over
    proc.send_signal(signal.SIGINT)
    out, _ = proc.communicate(timeout=60)
    assert proc.returncode == 130, out  # interrupted, cleanly
    summary = json.loads((run_dir / "summary.json").read_text())
    (window,) = summary["link_windows"]
    t0 = summary["t0"]
    # the window starts at the click (delivery slack 1 s) and lasts the 4 s asked for
    assert abs(t0 + window[0] - t_click) < 1.5, (t0 + window[0], t_click)
    assert window[1] - window[0] == pytest.approx(DROPOUT_S, abs=0.1)
    # the real outage is listed apart, from a2's own log: a1>a2 from the stop, ~OUTAGE_S
    if "t_stop" in shared:
        real = [o for o in summary["real_outages"] if o["link"] == "a1>a2"
                and abs(t0 + o["start"] - shared["t_stop"]) < 1.0]
        # it ends when a1 is heard again: when the others dial a1 (its port sorts last),
        # its kernel kept accepting their attempts while it was stopped (one per 0.45 s
        # each, given up after the 0.3 s open timeout), and its TLS listener seems to
        # work through that stale backlog first: measured ~4 s after a 5 s stop (none
        # when a1 dials; docs/reconnect.md "A stopped process"); 7 s bounds it
        assert len(real) == 1 and OUTAGE_S - 1.0 < real[0]["length"] < OUTAGE_S + 7.0, \
            summary["real_outages"]
    # the base station logged the acks (logging to stderr: what journald keeps)
    log = (run_dir / "logs" / "base.log").read_text()
    assert "pfleet.base INFO a1 acked link dropout *" in log
    assert "pfleet.base INFO a2 acked link dropout *" in log
    assert "pfleet.base INFO web control from 127.0.0.1: dropout on * for 4 s" in log
    # after Ctrl-C loopback leaves the figure to `pfleet log plot`, which draws it
    assert f"`pfleet log plot {run_dir}` draws it" in out
    from basestation.logtool import main as log_main

    assert log_main(["plot", str(run_dir)]) == 0
    assert (run_dir / "run.png").read_bytes()[:4] == b"\x89PNG"
