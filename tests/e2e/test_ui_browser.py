"""The trace viewer in a real browser: headless Chromium (Debian's package) driven by Playwright.

A real planner (`lgrl-planner serve`, bearer tokens on) serves a short run: one real scripted
KeyCorridor episode over HTTP, and one episode whose mission carries a <script>. The browser
opens /ui, is refused data until the token is pasted, follows the run to each episode, and
checks the decisions are shown in the order the trainer made them and that the script stays
text. Each decision draws its world state: the SVG's cells, objects, agent and outlined target
are held against the trace's WorldState, and pixels of a screenshot against Minigrid's colours,
on the real episode (partial view, so with unseen cells) and on a hand-made world that holds
every cell code and door state. Screenshots are written under the test's temporary folder.
"""

from __future__ import annotations

import io
import os
import shutil
import subprocess
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any, NamedTuple

import httpx
import pytest
from PIL import Image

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

    from lgrl_trainer.grounding.executor import ScriptedExecutor
    from lgrl_trainer.grounding.tracker import SubgoalTracker
    from lgrl_trainer.planning.planner_client import HttpPlanner
    from lgrl_trainer.runs.episodes import run_episode

    planner = RecordingPlanner(HttpPlanner(url, run_id=RUN_ID, token=TOKEN, outage_deadline_s=10.0))
    env = gym.make(ENV_ID)
    # a partial view, so the drawings hold unseen cells as well as walls, doors and objects
    tracker = SubgoalTracker(reward_mode="minigrid", observability="partial")
    try:
        result = run_episode(env, SEED, ScriptedExecutor(observability="partial"), tracker, planner, run_id=RUN_ID)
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


# A hand-made partial world with every cell code and door state: walls around; the agent at
# (1, 1) facing south; a yellow key, the three doors (open red, closed green, locked yellow), the
# blue ball the mission names, a purple box, goal and lava; the column x=5 not seen yet.
LEGEND_CELLS = [
    "#######",
    "#.KDA?#",
    "#..DB?#",
    "#GVD.?#",
    "#######",
]  # fmt: skip
LEGEND_WORLD = {
    "env_id": "MiniGrid-Legend-v0", "mission": "pick up the blue ball", "step": 0, "max_steps": 100,
    "observability": "partial", "width": 7, "height": 5, "cells": LEGEND_CELLS,
    "agent": {"pos": [1, 1], "dir": "south", "carrying": None},
    "objects": [{"type": "key", "color": "yellow", "pos": [2, 1]},
                {"type": "door", "color": "red", "pos": [3, 1], "state": "open"},
                {"type": "ball", "color": "blue", "pos": [4, 1]},
                {"type": "door", "color": "green", "pos": [3, 2], "state": "closed"},
                {"type": "box", "color": "purple", "pos": [4, 2]},
                {"type": "goal", "pos": [1, 3]},
                {"type": "lava", "pos": [2, 3]},
                {"type": "door", "color": "yellow", "pos": [3, 3], "state": "locked"}],
}  # fmt: skip


def legend_episode(url: str) -> str:
    """One decision on LEGEND_WORLD; its trace id."""
    body = {"run_id": RUN_ID, "episode_id": "legend", "world": LEGEND_WORLD, "history": []}
    r = httpx.post(f"{url}/v1/plan", json=body, headers={"Authorization": f"Bearer {TOKEN}"}, timeout=30)
    assert r.status_code == 200, r.text
    return r.json()["trace_id"]


class ServedRun(NamedTuple):
    planner: PlannerProcess
    scripted_ids: list[str]
    injected_ids: list[str]
    legend_id: str


@pytest.fixture(scope="module")
def served_run(tmp_path_factory: pytest.TempPathFactory) -> Iterator[ServedRun]:
    tmp = tmp_path_factory.mktemp("planner")
    with running_planner(tmp, env={"LGRL_PLANNER_AUTH_TOKENS": TOKEN}) as planner:
        yield ServedRun(planner, scripted_episode(planner.url), injected_episode(planner.url), legend_episode(planner.url))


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
    planner, scripted_ids, injected_ids, _ = served_run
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
    assert sorted(page.locator("a.episode-link").all_inner_texts()) == sorted([f"seed-{SEED}", "injected", "legend"])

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
    planner, scripted_ids, _, _ = served_run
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


# --- the world drawing ----------------------------------------------------------------------
# What world.js promises, in pixels: Minigrid's colours, and a point of each drawing that shows
# its colour (the drawing's own shapes, handles and keyholes elsewhere in the cell).

MINIGRID_RGB = {
    "red": (255, 0, 0), "green": (0, 255, 0), "blue": (0, 0, 255),
    "purple": (112, 39, 195), "yellow": (255, 255, 0), "grey": (100, 100, 100),
}  # fmt: skip
FLOOR, WALL, GOAL, LAVA = (0, 0, 0), (100, 100, 100), (0, 255, 0), (255, 128, 0)
UNSEEN, AGENT, TARGET = (196, 200, 208), (255, 0, 0), (0, 229, 255)
CODE_RGB = {"?": UNSEEN, ".": FLOOR, "#": WALL, "G": GOAL, "V": LAVA}
TOLERANCE = 30  # per channel: the sample points lie inside shapes, away from their smoothed edges

Sample = tuple[str, int, int, float, float, tuple[int, int, int]]  # what, x, y, where in the cell, colour


def object_samples(obj: dict[str, Any], outlined: bool) -> list[Sample]:
    x, y = obj["pos"]
    color = MINIGRID_RGB.get(obj.get("color") or "grey")
    what = " ".join(filter(None, (obj.get("state"), obj.get("color"), obj["type"])))
    points: dict[str, list[tuple[float, float, tuple[int, int, int]]]] = {
        "key": [(0.5, 0.55, color)],  # the shaft
        "ball": [(0.5, 0.5, color)],
        "box": [(0.5, 0.6, color)],
        "goal": [(0.5, 0.5, GOAL)],
        "lava": [(0.5, 0.5, LAVA)],
        "wall": [(0.5, 0.5, WALL)],
    }
    if obj["type"] == "door":
        dark = tuple(round(c * 0.45) for c in color)
        frame = [] if outlined else [(0.5, 0.07, color)]  # the target's outline covers the frame
        points["door"] = {
            "open": [(0.5, 0.5, FLOOR), *frame],
            "closed": [(0.5, 0.5, color)],
            "locked": [(0.3, 0.3, dark), *frame],
        }[obj["state"]]
    return [(what, x, y, fx, fy, rgb) for fx, fy, rgb in points[obj["type"]]]


def fits(obj: dict[str, Any], ref: dict[str, Any] | None) -> bool:
    return bool(ref) and obj["type"] == ref["type"] and (not ref.get("color") or obj.get("color") == ref["color"])


def expected_samples(trace: dict[str, Any]) -> list[Sample]:
    """Each cell's colour (the agent's red over its cell), then each outlined target's cyan."""
    world = trace["world"]
    ref = (trace.get("parsed_subgoal") or {}).get("object")
    objects = {tuple(o["pos"]): o for o in world["objects"]}
    agent = tuple(world["agent"]["pos"])
    out: list[Sample] = []
    for y, row in enumerate(world["cells"]):
        for x, code in enumerate(row):
            if (x, y) == agent:
                out.append(("agent", x, y, 0.5, 0.5, AGENT))
            elif (x, y) in objects:
                out += object_samples(objects[(x, y)], fits(objects[(x, y)], ref))
            else:
                out.append((f"code {code!r}", x, y, 0.5, 0.5, CODE_RGB[code]))
    out += [("target", *o["pos"], 0.07, 0.5, TARGET) for o in world["objects"] if fits(o, ref)]
    return out


DRAWN = """svg => ({
  px: Number(svg.dataset.cellPx),
  cells: [...svg.querySelectorAll("g.cells rect")].map(r => [Number(r.dataset.x), Number(r.dataset.y), r.dataset.code]),
  objects: [...svg.querySelectorAll("g.object")].map(g => [Number(g.dataset.x), Number(g.dataset.y),
    g.dataset.type, g.dataset.color, g.dataset.state]),
  agent: [...svg.querySelectorAll("polygon.agent")].map(a => [Number(a.dataset.x), Number(a.dataset.y), a.dataset.dir]),
  targets: [...svg.querySelectorAll("rect.target")].map(r => [Number(r.dataset.x), Number(r.dataset.y)]),
})"""


def check_elements(card, trace: dict[str, Any]) -> None:
    """The SVG's elements say what the trace's WorldState says, cell by cell."""
    world = trace["world"]
    drawn = card.locator("svg.world-grid").evaluate(DRAWN)
    rows = [[""] * world["width"] for _ in range(world["height"])]
    for x, y, code in drawn["cells"]:
        rows[y][x] = code
    assert ["".join(r) for r in rows] == world["cells"], f"decision at step {trace['step']}"
    want = [[*o["pos"], o["type"], o.get("color") or "", o.get("state") or ""] for o in world["objects"]]
    assert sorted(drawn["objects"]) == sorted(want)
    assert drawn["agent"] == [[*world["agent"]["pos"], world["agent"]["dir"]]]
    ref = (trace.get("parsed_subgoal") or {}).get("object")
    assert sorted(drawn["targets"]) == sorted(o["pos"] for o in world["objects"] if fits(o, ref))


def check_pixels(card, trace: dict[str, Any], shot: Path) -> int:
    """A screenshot of the drawing shows the colour each cell's content has in Minigrid; the
    number of points checked."""
    svg = card.locator("svg.world-grid")
    svg.scroll_into_view_if_needed()
    png = svg.screenshot(path=str(shot))
    # the cells' origin inside the screenshot (past the drawing's border), read off cell (0, 0)
    box = svg.bounding_box()
    origin = card.locator("g.cells rect[data-x='0'][data-y='0']").bounding_box()
    ox, oy, px = origin["x"] - box["x"], origin["y"] - box["y"], origin["width"]
    image = Image.open(io.BytesIO(png)).convert("RGB")
    wrong = []
    samples = expected_samples(trace)
    for what, x, y, fx, fy, rgb in samples:
        got = image.getpixel((int(ox + (x + fx) * px), int(oy + (y + fy) * px)))
        if any(abs(a - b) > TOLERANCE for a, b in zip(got, rgb)):
            wrong.append(f"{what} at ({x}, {y}) + ({fx}, {fy}): {got}, want {rgb}")
    assert not wrong, f"step {trace['step']}, screenshot {shot}:\n" + "\n".join(wrong)
    return len(samples)


def traces_by_id(url: str, episode_id: str) -> dict[str, dict[str, Any]]:
    page = httpx.get(f"{url}/v1/traces", params={"run_id": RUN_ID, "episode_id": episode_id},
                     headers={"Authorization": f"Bearer {TOKEN}"}).json()  # fmt: skip
    return {t["id"]: t for t in page["traces"]}


def open_episode(browser_context, url: str, episode_id: str):
    page = browser_context.new_page()
    page.goto(f"{url}/ui")
    page.evaluate(f"sessionStorage.setItem('lgrl.planner.token', '{TOKEN}')")
    page.goto(f"{url}/ui#run={RUN_ID}&episode={episode_id}")
    wait_ready(page)
    return page


def test_each_decision_draws_its_world(served_run, browser_context, tmp_path: Path) -> None:
    planner, scripted_ids, _, _ = served_run
    traces = traces_by_id(planner.url, f"seed-{SEED}")
    page = open_episode(browser_context, planner.url, f"seed-{SEED}")
    cards = page.locator("li.decision")
    assert cards.count() == len(scripted_ids)
    codes = set()
    for i, trace_id in enumerate(scripted_ids):
        card, trace = page.locator(f"#d-{trace_id}"), traces[trace_id]
        check_elements(card, trace)
        check_pixels(card, trace, tmp_path / f"world-{i}.png")
        codes |= set("".join(trace["world"]["cells"]))
        caption = card.locator("figure.world figcaption").inner_text()
        assert f"facing {trace['world']['agent']['dir']}" in caption
    assert {"?", "#", "D", "."} <= codes, "the partial episode should show unseen cells, walls and doors"


def test_every_cell_code_and_door_state_in_minigrid_colours(served_run, browser_context, tmp_path: Path) -> None:
    planner, _, injected_ids, legend_id = served_run
    trace = traces_by_id(planner.url, "legend")[legend_id]
    assert trace["parsed_subgoal"]["object"] == {"type": "ball", "color": "blue"}, trace["subgoal"]
    page = open_episode(browser_context, planner.url, "legend")
    card = page.locator(f"#d-{legend_id}")
    check_elements(card, trace)
    assert check_pixels(card, trace, tmp_path / "legend.png") >= 7 * 5 + 1
    assert "target: the blue ball, outlined" in card.locator("figure.world figcaption").inner_text()
    page.screenshot(path=str(tmp_path / "legend-page.png"), full_page=True)

    # a world state without cells still draws its objects and the agent, and says what is missing
    page.goto(f"{planner.url}/ui#run={RUN_ID}&episode=injected")
    wait_ready(page)
    first = page.locator(f"#d-{injected_ids[0]}")
    assert first.locator("svg.world-grid g.object").count() == 3
    assert first.locator("svg.world-grid polygon.agent").count() == 1
    assert "no cell map" in first.locator("figure.world figcaption").inner_text()
