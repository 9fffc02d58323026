"""Make the README's screenshot of the trace viewer (docs/img/trace-viewer.png).

It starts a real planner on loopback (a temporary data dir), runs a few scripted KeyCorridor
episodes against it over HTTP, so the trace store holds a real run, then opens the viewer on one
episode in headless Chromium (Debian's package, driven by Playwright) and saves a screenshot.

The default backend is `noisy-rule`: the rule plan with seeded, LLM-like mistakes, labelled
"simulated" in every answer. It goes through the same prompt/parse/re-ask path as an LLM, so
the viewer shows a prompt, a reasoning and a raw answer, with no API key and no network.

    .venv/bin/python scripts/make_screenshot.py --out docs/img/trace-viewer.png
"""

from __future__ import annotations

import argparse
import logging
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import gymnasium as gym
import httpx
import minigrid  # noqa: F401  (registers the envs)

from lgrl_trainer.grounding.executor import ScriptedExecutor
from lgrl_trainer.grounding.tracker import SubgoalTracker
from lgrl_trainer.planning.planner_client import HttpPlanner
from lgrl_trainer.rl.config import resolve_env_id
from lgrl_trainer.runs.episodes import run_episode

log = logging.getLogger("make_screenshot")

CHROMIUM_FLAGS = [
    "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
    "--disable-background-networking", "--disable-component-update", "--disable-sync",
]  # fmt: skip


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def start_planner(data_dir: Path, backend: str, error_rate: float) -> tuple[subprocess.Popen, str]:
    port = free_port()
    exe = Path(sys.executable).with_name("lgrl-planner")
    cmd = [str(exe), "serve", "--host", "127.0.0.1", "--port", str(port), "--data-dir", str(data_dir), "--backend", backend]
    env = {**os.environ, "LGRL_PLANNER_NOISY_ERROR_RATE": str(error_rate)}
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, start_new_session=True)
    url = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"planner exited with {proc.returncode}: {proc.stderr.read().decode(errors='replace')[-2000:]}")
        try:
            if httpx.get(f"{url}/readyz", timeout=2).status_code == 200:
                return proc, url
        except httpx.HTTPError:
            time.sleep(0.2)
    proc.kill()
    raise TimeoutError(f"planner at {url} not ready after 60s")


def serve_run(url: str, env_id: str, seeds: list[int], run_id: str) -> None:
    planner = HttpPlanner(url, run_id=run_id, outage_deadline_s=10.0)
    env = gym.make(env_id)
    try:
        for seed in seeds:
            tracker = SubgoalTracker(reward_mode="minigrid")
            result = run_episode(env, seed, ScriptedExecutor(), tracker, planner, run_id=run_id)
            log.info("seed %d: %s in %d steps, %d decisions", seed, "solved" if result.success else "not solved", result.steps, result.planner_calls)
    finally:
        planner.close()
        env.close()


def first_decision(url: str, run_id: str, episode_id: str) -> str | None:
    """The episode's first decision: shown opened (prompt, reasoning, raw answer) at the top."""
    traces = httpx.get(f"{url}/v1/traces", params={"run_id": run_id, "episode_id": episode_id, "limit": 500}).json()["traces"]
    traces.sort(key=lambda t: (t["step"], t["ts"]))
    return traces[0]["id"] if traces else None


def screenshot(url: str, out: Path, chromium: str, width: int, height: int) -> None:
    from playwright.sync_api import sync_playwright

    out.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="lgrl-chromium-") as profile, sync_playwright() as p:
        context = p.chromium.launch_persistent_context(
            profile, executable_path=chromium, headless=True, args=CHROMIUM_FLAGS, viewport={"width": width, "height": height}
        )
        try:
            page = context.new_page()
            page.goto(url)
            page.wait_for_selector("body[data-state=ready]", timeout=30_000)
            page.evaluate("window.scrollTo(0, 0)")  # the selected decision scrolled itself into view
            page.screenshot(path=str(out))
        finally:
            context.close()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--out", type=Path, default=Path("docs/img/trace-viewer.png"))
    parser.add_argument("--env", default="KeyCorridorS3R3")
    parser.add_argument("--seeds", default="0,2,3", help="episodes to run, comma-separated seeds; the first is shown")
    parser.add_argument("--backend", default="noisy-rule", help="planner backend (default noisy-rule: simulated LLM errors)")
    parser.add_argument("--error-rate", type=float, default=0.3, help="noisy-rule's share of wrong answers")
    parser.add_argument("--chromium", default="/usr/bin/chromium", help="Debian's chromium (apt-get install chromium)")
    parser.add_argument("--size", default="1280x1100", help="viewport WxH")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    logging.getLogger("httpx").setLevel(logging.WARNING)
    if not Path(args.chromium).exists():
        log.error("%s not found: apt-get install -y chromium chromium-driver", args.chromium)
        return 2
    env_id = resolve_env_id(args.env)
    seeds = [int(s) for s in args.seeds.split(",")]
    width, height = (int(v) for v in args.size.split("x"))
    run_id = f"{args.env.lower()}-scripted"
    with tempfile.TemporaryDirectory(prefix="lgrl-planner-") as data_dir:
        proc, url = start_planner(Path(data_dir), args.backend, args.error_rate)
        try:
            serve_run(url, env_id, seeds, run_id)
            page_url = f"{url}/ui#run={run_id}&episode=seed-{seeds[0]}"
            chosen = first_decision(url, run_id, f"seed-{seeds[0]}")
            if chosen:
                page_url += f"&trace={chosen}"
            screenshot(page_url, args.out, args.chromium, width, height)
        finally:
            proc.send_signal(signal.SIGTERM)
            proc.wait(timeout=15)
    log.info("wrote %s (%.0f KiB)", args.out, args.out.stat().st_size / 1024)
    return 0


if __name__ == "__main__":
    sys.exit(main())
