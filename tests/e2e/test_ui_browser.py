"""The trace viewer in a real browser: headless Chromium (Debian's package) driven by Playwright.

A real planner (`lgrl-planner serve`, bearer tokens on) serves a short run: one real scripted
KeyCorridor episode over HTTP, and one episode whose mission carries a <script>. The browser
opens /ui, is refused data until the token is pasted, follows the run to each episode, and
checks the decisions are shown in the order the trainer made them and that the script stays
text. A screenshot is written under the test's temporary folder.
"""

from __future__ import annotations

import os
import shutil
import subprocess
from collections.abc import Iterator, Sequence
from pathlib import Path

import httpx
import pytest

sync_api = pytest.importorskip("playwright.sync_api", reason="playwright is in requirements-dev.txt: run `make install`")

expect = sync_api.expect

from planner_server import PlannerProcess, running_planner  # noqa: E402  (tests/e2e helper)

CHROMIUM = "/usr/bin/chromium"
CHROMIUM_FLAGS = [
    "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
    "--disable-background-networking", "--disable-component-update", "--disable-sync",
]  # fmt: skip
TOKEN = "browser-test-token"
RUN_ID = "browser-run"
INJECTED = "pick up the purple box <script>window.__pwned=1</script>"
ENV_ID = "MiniGrid-KeyCorridorS3R1-v0"
SEED = 0


def ensure_chromium() -> str:
    """Debian's chromium (and chromium-driver), installed with apt-get where missing."""
    if os.path.exists(CHROMIUM):
        return CHROMIUM
    apt = shutil.which("apt-get")
    if apt is None or os.geteuid() != 0:
        pytest.skip(f"{CHROMIUM} is missing and cannot be installed here (needs root and apt-get): apt-get install chromium chromium-driver")
    env = {**os.environ, "DEBIAN_FRONTEND": "noninteractive"}
    for cmd in ([apt, "update", "-q"], [apt, "install", "-y", "-q", "chromium", "chromium-driver"]):
        result = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=900)
        if result.returncode != 0:
            pytest.skip(f"`{' '.join(cmd)}` failed, so no browser for this test:\n{result.stderr[-2000:]}")
    return CHROMIUM


class RecordingPlanner:
    """The HTTP planner, remembering the trace id of every answer in the order asked."""

    def __init__(self, inner) -> None:
        self.inner = inner
        self.trace_ids: list[str] = []

    def plan_batch(self, requests: Sequence) -> list:
        answers = self.inner.plan_batch(requests)
        self.trace_ids += [a.trace_id for a in answers if hasattr(a, "trace_id")]
        return answers

    def close(self) -> None:
        self.inner.close()


def scripted_episode(url: str) -> list[str]:
    """One real scripted episode over HTTP; the trace ids of its decisions, in order."""
    import gymnasium as gym
    import minigrid  # noqa: F401

    from lgrl_trainer.episodes import run_episode
    from lgrl_trainer.executor import ScriptedExecutor
    from lgrl_trainer.planner_client import HttpPlanner
    from lgrl_trainer.tracker import SubgoalTracker

    planner = RecordingPlanner(HttpPlanner(url, run_id=RUN_ID, token=TOKEN, outage_deadline_s=10.0))
    env = gym.make(ENV_ID)
    try:
        result = run_episode(env, SEED, ScriptedExecutor(), SubgoalTracker(reward_mode="minigrid"), planner, run_id=RUN_ID)
    finally:
        planner.close()
        env.close()
    assert result.success, f"the scripted agent should solve {ENV_ID} seed {SEED}: {result}"
    assert len(planner.trace_ids) >= 2
    return planner.trace_ids


def injected_episode(url: str) -> list[str]:
    """Two decisions of an episode whose mission holds a script (the rule planner refuses the
    mission; the decisions are traced all the same)."""
    world = {
        "env_id": "MiniGrid-UnlockPickup-v0", "mission": INJECTED, "step": 0, "max_steps": 288,
        "observability": "full", "width": 11, "height": 6,
        "agent": {"pos": [2, 3], "dir": "east", "carrying": None},
        "objects": [{"type": "key", "color": "purple", "pos": [3, 1]},
                    {"type": "door", "color": "purple", "pos": [5, 3], "state": "locked"},
                    {"type": "box", "color": "purple", "pos": [8, 2]}],
    }  # fmt: skip
    for step in (0, 5):
        body = {"run_id": RUN_ID, "episode_id": "injected", "world": {**world, "step": step}, "history": []}
        r = httpx.post(f"{url}/v1/plan", json=body, headers={"Authorization": f"Bearer {TOKEN}"}, timeout=30)
        assert r.status_code in (200, 422, 502), r.text
    page = httpx.get(f"{url}/v1/traces", params={"run_id": RUN_ID, "episode_id": "injected"},
                     headers={"Authorization": f"Bearer {TOKEN}"}).json()
    ids = [t["id"] for t in sorted(page["traces"], key=lambda t: t["step"])]
    assert len(ids) == 2
    return ids


@pytest.fixture(scope="module")
def served_run(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[PlannerProcess, list[str], list[str]]]:
    tmp = tmp_path_factory.mktemp("planner")
    with running_planner(tmp, env={"LGRL_PLANNER_AUTH_TOKENS": TOKEN}) as planner:
        yield planner, scripted_episode(planner.url), injected_episode(planner.url)


@pytest.fixture(scope="module")
def browser_context(tmp_path_factory: pytest.TempPathFactory):
    executable = ensure_chromium()
    profile = tmp_path_factory.mktemp("chromium-profile")
    with sync_api.sync_playwright() as p:
        context = p.chromium.launch_persistent_context(
            str(profile), executable_path=executable, headless=True, args=CHROMIUM_FLAGS,
            viewport={"width": 1280, "height": 900},
        )
        try:
            yield context
        finally:
            context.close()


def wait_ready(page) -> None:
    # a CSS wait: the page's CSP forbids the eval behind a string wait_for_function
    page.wait_for_selector("body:not([data-state=loading])", timeout=20_000)


def test_viewer_follows_a_run_to_its_decisions(served_run, browser_context, tmp_path: Path) -> None:
    planner, scripted_ids, injected_ids = served_run
    page = browser_context.new_page()
    errors: list[str] = []
    page.on("pageerror", lambda exc: errors.append(str(exc)))

    # Without a token the page loads, but the planner refuses its data.
    page.goto(f"{planner.url}/ui")
    wait_ready(page)
    assert page.evaluate("document.body.dataset.state") == "error"
    assert "bearer token" in page.locator("#status").inner_text()

    page.fill("#token-input", TOKEN)
    page.click("#token-form button[type=submit]")
    wait_ready(page)
    assert page.evaluate("document.body.dataset.state") == "ready"
    assert page.evaluate("sessionStorage.getItem('lgrl.planner.token')") == TOKEN

    # runs -> the run -> its episodes
    page.click(f"a.run-link:text-is('{RUN_ID}')")
    page.wait_for_selector("#episodes")
    wait_ready(page)
    assert sorted(page.locator("a.episode-link").all_inner_texts()) == sorted([f"seed-{SEED}", "injected"])

    # the scripted episode: every decision, in the order the trainer asked for them
    page.click(f"a.episode-link:text-is('seed-{SEED}')")
    page.wait_for_selector("#decisions")
    wait_ready(page)
    shown = page.eval_on_selector_all("li.decision", "cards => cards.map(c => c.id.slice(2))")
    assert shown == scripted_ids
    steps = [int(s.split()[1]) for s in page.locator("li.decision .decision-step").all_inner_texts()]
    assert steps == sorted(steps) and steps[0] == 0
    first = httpx.get(f"{planner.url}/v1/traces/{scripted_ids[0]}", headers={"Authorization": f"Bearer {TOKEN}"}).json()
    assert page.locator("li.decision .decision-subgoal").first.inner_text() == first["subgoal"]
    assert page.locator("li.decision").first.locator(".field summary").first.inner_text() == "description"
    assert first["description"] in page.locator("li.decision").first.inner_text()
    page.screenshot(path=str(tmp_path / "trace-viewer-episode.png"), full_page=True)

    # the injected episode: the script is shown as text and never runs
    page.click("a.crumb-run")
    page.wait_for_selector("#episodes")
    page.click("a.episode-link:text-is('injected')")
    page.wait_for_selector("#decisions")
    wait_ready(page)
    assert page.eval_on_selector_all("li.decision", "cards => cards.map(c => c.id.slice(2))") == injected_ids
    assert page.locator("#episode-mission").inner_text() == INJECTED
    assert page.locator("text=<script>window.__pwned=1</script>").count() >= 1
    assert page.evaluate("typeof window.__pwned") == "undefined"
    assert page.evaluate("[...document.scripts].filter(s => s.textContent.includes('__pwned')).length") == 0
    page.screenshot(path=str(tmp_path / "trace-viewer-injected.png"), full_page=True)
    assert (tmp_path / "trace-viewer-episode.png").stat().st_size > 10_000
    assert errors == []


def test_links_carry_the_view_and_its_filters(served_run, browser_context) -> None:
    planner, scripted_ids, _ = served_run
    page = browser_context.new_page()
    page.goto(f"{planner.url}/ui")
    page.evaluate(f"sessionStorage.setItem('lgrl.planner.token', '{TOKEN}')")

    # a shared link to one decision opens that episode with the decision selected
    chosen = scripted_ids[-1]
    page.goto(f"{planner.url}/ui#run={RUN_ID}&episode=seed-{SEED}&trace={chosen}")
    wait_ready(page)
    assert page.locator("li.decision.selected").get_attribute("id") == f"d-{chosen}"
    assert page.locator("li.decision.selected details[open]").count() >= 3  # its prompt, plan ... are open

    # a link to the decision alone shows it, its mission, and the way to its episode
    page.goto(f"{planner.url}/ui#trace={chosen}")
    expect(page.locator("li.decision")).to_have_count(1)
    assert page.locator("li.decision").get_attribute("id") == f"d-{chosen}"
    trace = httpx.get(f"{planner.url}/v1/traces/{chosen}", headers={"Authorization": f"Bearer {TOKEN}"}).json()
    assert page.locator("li.decision .mission").inner_text() == trace["world"]["mission"]
    page.click("a.episode-link")
    expect(page.locator("li.decision")).to_have_count(len(scripted_ids))

    # filters go into the URL: a backend that never answered shows nothing, "rule" shows it all
    # (expect() retries: the new view renders after the hashchange event, not at once)
    page.fill("#f-backend", "deepseek")
    page.click("#filters button[type=submit]")
    expect(page.locator("#view")).to_contain_text("No decisions match")
    assert "backend=deepseek" in page.url
    expect(page.locator("li.decision")).to_have_count(0)
    page.fill("#f-backend", "rule")
    page.select_option("#f-cached", "false")
    page.click("#filters button[type=submit]")
    expect(page.locator("li.decision")).to_have_count(len(scripted_ids))
    assert "backend=rule" in page.url and "cached=false" in page.url
    shared = page.url
    page.select_option("#f-cached", "true")
    page.click("#filters button[type=submit]")
    expect(page.locator("#view")).to_contain_text("No decisions match")  # no hit in a first run

    # the same URL in a fresh tab gives the same view, once that tab has its own token
    other = browser_context.new_page()
    other.goto(shared)
    wait_ready(other)
    assert "bearer token" in other.locator("#status").inner_text()
    other.fill("#token-input", TOKEN)
    other.click("#token-form button[type=submit]")
    wait_ready(other)
    assert other.locator("li.decision").count() == len(scripted_ids)
    assert other.input_value("#f-backend") == "rule"
    assert other.input_value("#f-cached") == "false"
