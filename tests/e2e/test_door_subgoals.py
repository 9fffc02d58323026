"""The rule planner's `door_subgoals` option end to end: a real `lgrl-planner serve` started with
LGRL_PLANNER_RULE_DOOR_SUBGOALS=all answers scripted KeyCorridor episodes exactly as the
in-process planner does with `eval --door-subgoals all`, its traces name the closed doors, and the
default stays what every committed result used (fewer subgoals, no door before the key)."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path
from typing import Any

import httpx
import pytest
from test_eval_over_http import all_traces  # tests/e2e helper

from planner_server import console_script, running_planner

ENVS = ("MiniGrid-KeyCorridorS3R1-v0", "MiniGrid-KeyCorridorS3R3-v0")
EPISODES = 12
SEED = 3100
TABLE = ("success_rate", "avg_steps", "planner_calls_per_episode")


def eval_command(out: Path, *extra: str) -> list[str]:
    return [console_script("lgrl-trainer"), "--log-level", "WARNING", "eval", "--agent", "scripted",
            "--env", ",".join(ENVS), "--episodes", str(EPISODES), "--seed", str(SEED), "--json", str(out), *extra]  # fmt: skip


def run_evals(commands: dict[str, list[str]], outs: dict[str, Path]) -> dict[str, list[dict[str, Any]]]:
    procs = {name: subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True) for name, cmd in commands.items()}
    rows = {}
    for name, proc in procs.items():
        output, _ = proc.communicate(timeout=300)
        assert proc.returncode == 0, f"{' '.join(commands[name])} failed ({proc.returncode}):\n{output}"
        rows[name] = json.loads(outs[name].read_text())["results"]
        assert tuple(r["env"] for r in rows[name]) == ENVS
    return rows


@pytest.mark.parametrize("approach", [False, True], ids=["doors", "doors+approach"])
def test_door_subgoals_over_http_match_in_process(tmp_path: Path, approach: bool) -> None:
    outs = {name: tmp_path / f"{name}.json" for name in ("default", "local", "http")}
    env = {"LGRL_PLANNER_RULE_DOOR_SUBGOALS": "all", "LGRL_PLANNER_RULE_APPROACH_SUBGOALS": str(approach).lower()}
    with running_planner(tmp_path, env=env) as planner:
        rows = run_evals(
            {
                "default": eval_command(outs["default"]),
                "local": eval_command(outs["local"], "--door-subgoals", "all", *(["--approach-subgoals"] if approach else [])),
                "http": eval_command(outs["http"], "--planner-url", planner.url),
            },
            outs,
        )
        with httpx.Client(base_url=planner.url, timeout=30.0) as client:
            traces = all_traces(client, "eval-full")
            assert client.get("/readyz").json()["rules"] == {"door_subgoals": "all", "approach_subgoals": approach}
    for default, local, remote in zip(rows["default"], rows["local"], rows["http"]):
        assert {k: remote[k] for k in TABLE} == {k: local[k] for k in TABLE}, local["env"]
        assert local["success_rate"] == default["success_rate"] == 1.0
        # A door before the key's room in most episodes: more subgoals than the default's.
        assert local["planner_calls_per_episode"] > default["planner_calls_per_episode"]
    # The first decision of an episode names the key room's door wherever its colour is unique.
    first = [t for t in traces if t["world"]["step"] == 0]
    assert len(first) == EPISODES * len(ENVS)
    opens = [t for t in first if t["parsed_subgoal"]["verb"] == "open"]
    if approach:  # every pick-up follows a go-to of the same object
        for t in traces:
            plan = t["plan"]
            for before, sg in zip(plan, plan[1:]):
                if sg["verb"] == "pick_up":
                    assert (before["verb"], before["object"]) == ("go_to", sg["object"]), plan
    assert len(opens) >= len(first) // 2
    for t in opens:
        door = t["parsed_subgoal"]["object"]
        states = {o["state"] for o in t["world"]["objects"] if o["type"] == "door" and o["color"] == door["color"]}
        assert states == {"closed"}, t["world"]["mission"]


def test_door_subgoals_setting_is_checked_at_start(tmp_path: Path) -> None:
    with pytest.raises(RuntimeError, match="rule_door_subgoals"):
        with running_planner(tmp_path, env={"LGRL_PLANNER_RULE_DOOR_SUBGOALS": "some"}):
            pass


def test_eval_warns_only_when_the_services_rule_settings_differ_from_its_own(tmp_path: Path) -> None:
    """The service plans with its own rule settings, which /readyz reports; eval compares them
    with the subgoals it asks for and says which settings differ, and nothing when they match."""
    out = tmp_path / "e.json"
    one = ["--episodes", "1"]
    with running_planner(tmp_path, env={"LGRL_PLANNER_RULE_DOOR_SUBGOALS": "all"}) as planner:
        same = subprocess.run(eval_command(out, "--planner-url", planner.url, "--door-subgoals", "all", *one),
                              capture_output=True, text=True, timeout=300)
        other = subprocess.run(eval_command(out, "--planner-url", planner.url, "--approach-subgoals", *one),
                               capture_output=True, text=True, timeout=300)
    assert same.returncode == 0 and other.returncode == 0, same.stderr[-2000:] + other.stderr[-2000:]
    assert "rule settings" not in same.stderr and "plans with" not in same.stderr, same.stderr
    assert (f"planner at {planner.url}: the service plans with LGRL_PLANNER_RULE_DOOR_SUBGOALS=all "
            "LGRL_PLANNER_RULE_APPROACH_SUBGOALS=false; these subgoals need LGRL_PLANNER_RULE_DOOR_SUBGOALS=goal "
            "LGRL_PLANNER_RULE_APPROACH_SUBGOALS=true") in other.stderr, other.stderr
