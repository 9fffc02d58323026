"""Where a trained policy's episodes go wrong: `python -m lgrl_trainer.diagnosis failures`.

    python -m lgrl_trainer.diagnosis failures --checkpoint RUN_DIR --env GoToObj [--episodes 100] [--json OUT]

Each episode runs as `lgrl-trainer eval` runs it (seeds 0..N-1, sampled actions, subgoals from the
in-process rule planner with the view the run trained with), and is sorted by how it ended:

- `success`;
- `timeout`: the env's step limit, by the subgoal it was on, its colour left out (`pick up the ... key`);
- `done` / `toggle` ended it (the GoTo envs end on either): facing the mission's object, another
  object, or nothing;
- `other`: any other ending (a wrong pickup ending a Fetch episode, say).

For each failure it also counts the distinct cells the agent stood on (a policy that turns in
place covers one or two) and the actions it took, and for every episode the Manhattan distance
from the agent to the nearest object at the start, so that success can be read against distance.
A timeout on a subgoal that names an object in the grid (`go to the box`) also says where that
object was when time ran out: its Manhattan distance from the agent and whether it was in view,
which tells an agent that stops short of a visible object from one that never finds it.
`boxes_toggled_open` counts the episodes in which the agent toggled a box it faced, by the
subgoal it was on: Minigrid replaces a toggled box with its contents, so an UnlockPickup episode
whose box is toggled can no longer be won (it times out "without a subgoal": the planner finds
no box to plan for).

Whether the agent closes in on what it can see (`closing_in_on_a_visible_object`): at every
step where the current subgoal names an object (go to, pick up, open, close) that is in view,
the actions that begin a cheapest way to face it are worked out over the whole grid
(`lgrl_trainer.grounding.executor.shortest_first_actions`), and the report gives the policy's mean
probability on them, and how often the action it took, and its most likely one, was one of them.
A shortest-path agent scores 1 on all three. Once the object is in front, `facing_it` gives, by
subgoal, the probability of the action that finishes it (pickup for a pick-up, toggle for an
open or close) and how often it was taken.

`--mission-replace OLD=NEW` rewords the mission the policy reads (the planner and the env keep
theirs): `box=ball` asks whether an agent that never saw "box" in a KeyCorridor mission is
thrown by the word, as opposed to by the layout.

`failures_stuck_on_one_action` counts the failed episodes in which the agent took one action
STUCK_RUN times or more in a row on one cell (`forward` into a wall, `pickup` with full hands), by
that action: the loops an action that changes nothing keeps going.

`--show N` adds the first N failed episodes step by step (`failed_episodes`): for each subgoal
in turn, the actions taken under it with the agent's cell, repeats run together ("forward at
(4, 3) x70": pressing into a wall), and what it faced when that was an object.

A success can still be slow. Each successful seed is also played by the scripted executor
(`lgrl_trainer.grounding.executor`, shortest paths over what it has seen, the same planner and
view): `successes_against_scripted` gives both mean step counts over those seeds, the quartiles
of the agent's extra steps, and both action counts per success (turns against walks).
"""

from __future__ import annotations

import json
import logging
from collections import Counter, defaultdict
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import gymnasium as gym
import minigrid  # noqa: F401  (registers the MiniGrid-* and BabyAI-* envs)
from minigrid.core.actions import Actions

from lgrl_shared.schemas import Subgoal
from lgrl_trainer.grounding.completion import current_view
from lgrl_trainer.grounding.executor import shortest_first_actions
from lgrl_trainer.grounding.tracker import SubgoalTracker
from lgrl_trainer.grounding.world import base_env
from lgrl_trainer.planning.local_planner import LocalPlanner, run_rule_options
from lgrl_trainer.runs.episodes import run_episode

log = logging.getLogger(__name__)

OBJECTS = ("key", "ball", "box")


VERBS_THAT_FACE = ("go_to", "pick_up", "open", "close")
ACTION_WHEN_FACING = {"pick_up": Actions.pickup, "open": Actions.toggle, "close": Actions.toggle}
"""What finishes a subgoal once its object is in front (a go_to is finished by facing it)."""


@dataclass
class _Closeness:
    steps: int = 0
    p_shortest: float = 0.0
    taken: int = 0
    most_likely: int = 0

    def report(self) -> dict[str, Any]:
        return {"steps": self.steps, "p_shortest_path_mean": self.p_shortest / self.steps,
                "taken_on_a_shortest_path": self.taken / self.steps,
                "most_likely_on_a_shortest_path": self.most_likely / self.steps}


@dataclass
class _Finishing:
    steps: int = 0
    p_action: float = 0.0
    taken: int = 0

    def report(self) -> dict[str, Any]:
        return {"steps": self.steps, "p_action_mean": self.p_action / self.steps, "taken": self.taken / self.steps}


def _named_by(obj: Any, subgoal: Subgoal) -> bool:
    """`obj` (a grid cell's WorldObj, or None) is of the type and colour the subgoal names."""
    ref = subgoal.object
    return obj is not None and obj.type == ref.type and ref.color in (None, obj.color)


def _faces(env: gym.Env, subgoal: Subgoal) -> bool:
    u = base_env(env)
    return _named_by(u.grid.get(*u.front_pos), subgoal)


@dataclass
class _ClosingIn:
    """How closely a policy walks to the object of its subgoal while that object is in view, over
    all steps and by subgoal (its colour left out: `go to the ... box`)."""

    total: _Closeness = field(default_factory=_Closeness)
    by_subgoal: dict[str, _Closeness] = field(default_factory=lambda: defaultdict(_Closeness))
    facing: dict[str, _Finishing] = field(default_factory=lambda: defaultdict(_Finishing))

    def add(self, env: gym.Env, subgoal: Subgoal | None, action: int, probs: Any) -> None:
        """One step, before `action` is taken; `probs` is the policy's distribution (None: not a policy)."""
        if probs is None or subgoal is None or subgoal.verb not in VERBS_THAT_FACE or subgoal.object.type == "goal":
            return
        name = f"{subgoal.verb.replace('_', ' ')} the ... {subgoal.object.type}"
        if subgoal.verb in ACTION_WHEN_FACING and _faces(env, subgoal):
            finish = self.facing[name]
            finish.steps += 1
            finish.p_action += float(probs[ACTION_WHEN_FACING[subgoal.verb]])
            finish.taken += int(action == ACTION_WHEN_FACING[subgoal.verb])
            return
        where = subgoal_object_state(env, subgoal)
        if where is None or not where[1]:
            return
        best = shortest_first_actions(env, subgoal.object)
        if not best:
            return
        p = float(sum(float(probs[a]) for a in best))
        for c in (self.total, self.by_subgoal[name]):
            c.steps += 1
            c.p_shortest += p
            c.taken += int(action in best)
            c.most_likely += int(int(probs.argmax()) in best)

    def report(self) -> dict[str, Any] | None:
        if not self.total.steps:
            return None
        return {**self.total.report(),
                "by_subgoal": {k: v.report() for k, v in sorted(self.by_subgoal.items(), key=lambda kv: -kv[1].steps)},
                "facing_it": {k: v.report() for k, v in sorted(self.facing.items(), key=lambda kv: -kv[1].steps)}}


@dataclass
class _Watched:
    """An Agent that keeps, for each step, the action, the agent's cell and what it faced."""

    inner: Any
    steps: list[tuple[int, tuple[int, int], str | None, str | None]] = field(default_factory=list)
    subgoal: Subgoal | None = None  # the last one acted on
    closing_in: _ClosingIn | None = None  # fed at each step when set

    def reset(self, env, obs) -> None:
        self.steps = []
        self.subgoal = None
        self.inner.reset(env, obs)

    @property
    def stuck(self) -> bool:
        """The scripted executor's "no way to do this subgoal" (runs.episodes asks again on it)."""
        return bool(getattr(self.inner, "stuck", False))

    def act(self, env, obs, subgoal, plan) -> int:
        action = self.inner.act(env, obs, subgoal, plan)
        if self.closing_in is not None:
            self.closing_in.add(env, subgoal, int(action), getattr(self.inner, "last_probs", None))
        u = base_env(env)
        front = u.grid.get(*u.front_pos)
        faced = None if front is None else f"{front.color} {front.type}"
        self.steps.append((int(action), (int(u.agent_pos[0]), int(u.agent_pos[1])), faced, subgoal.text if subgoal else None))
        self.subgoal = subgoal
        return action


def _objects_by_distance(env: gym.Env, fits: Callable[[Any], bool]) -> list[tuple[int, tuple[int, int]]]:
    """(Manhattan distance from the agent, cell) of each object in the grid that `fits`, nearest first."""
    u = base_env(env)
    ax, ay = int(u.agent_pos[0]), int(u.agent_pos[1])
    return sorted((abs(x - ax) + abs(y - ay), (x, y)) for x in range(u.width) for y in range(u.height)
                  if (c := u.grid.get(x, y)) is not None and fits(c))


def subgoal_object_state(env: gym.Env, subgoal: Subgoal | None) -> tuple[int, bool] | None:
    """(Manhattan distance from the agent, in view now) of the nearest object in the grid that
    `subgoal` names; None when it names none there (carried, or no such object)."""
    if subgoal is None:
        return None
    found = _objects_by_distance(env, lambda c: _named_by(c, subgoal))
    if not found:
        return None
    view = current_view(base_env(env))
    return found[0][0], bool(any(view[x, y] for _, (x, y) in found))


def nearest_object_distance(env: gym.Env) -> int | None:
    """Manhattan distance from the agent to the nearest key, ball or box (None: there is none)."""
    found = _objects_by_distance(env, lambda c: c.type in OBJECTS)
    return found[0][0] if found else None


def ending(mission: str, success: bool, steps: int, max_steps: int, last: tuple) -> str:
    """How one episode ended (the categories of the module docstring)."""
    if success:
        return "success"
    action, _, faced, subgoal = last
    if steps >= max_steps:
        return f"timeout on {_pattern(subgoal)}" if subgoal else "timeout without a subgoal"
    name = Actions(action).name
    if name in ("done", "toggle"):
        if faced is None:
            return f"{name} facing nothing"
        what = "the mission's object" if faced in mission else "an object not the mission's" if faced.split()[1] in OBJECTS else faced.split()[1]
        return f"{name} facing {what}"
    return f"other ({name})"


def _pattern(subgoal: str) -> str:
    """A subgoal's text with its colour left out, quoted: "pick up the red key" -> "'pick up the ... key'"."""
    verb, _, what = subgoal.partition(" the ")
    return f"'{verb} the ... {what.split()[-1]}'" if what else f"'{subgoal}'"


def first_box_toggle(steps: list[tuple]) -> str | None:
    """The subgoal (its pattern; "no subgoal" without one) the agent was on when it first toggled a
    box it faced, or None if it never did. Toggling a box replaces it with its contents (Minigrid's
    Box.toggle), so a box the mission asks for is gone, and the episode with it."""
    for action, _, faced, subgoal in steps:
        if action == Actions.toggle and faced is not None and faced.endswith(" box"):
            return _pattern(subgoal) if subgoal else "no subgoal"
    return None


def _quartiles(values: list[int]) -> list[int]:
    ordered = sorted(values)
    return [ordered[len(ordered) * q // 4] for q in (1, 2, 3)]


@dataclass
class _AgainstScripted:
    """The steps of a policy's successes next to the scripted executor's on the same seeds."""

    planner: LocalPlanner
    observability: str
    agent_steps: list[int] = field(default_factory=list)
    scripted_steps: list[int] = field(default_factory=list)
    agent_actions: Counter[str] = field(default_factory=Counter)
    scripted_actions: Counter[str] = field(default_factory=Counter)

    def add(self, env: gym.Env, seed: int, steps: int, actions: list[int]) -> None:
        from lgrl_trainer.grounding.executor import ScriptedExecutor

        scripted = _Watched(ScriptedExecutor(observability=self.observability))
        tracker = SubgoalTracker(reward_mode="minigrid", observability=self.observability)
        result = run_episode(env, seed, scripted, tracker, self.planner, run_id="failures-scripted")
        self.agent_steps.append(steps)
        self.scripted_steps.append(result.steps)
        self.agent_actions.update(Actions(a).name for a in actions)
        self.scripted_actions.update(Actions(a).name for a, *_ in scripted.steps)

    def report(self) -> dict[str, Any] | None:
        n = len(self.agent_steps)
        if not n:
            return None
        extra = [a - b for a, b in zip(self.agent_steps, self.scripted_steps)]
        return {
            "successes": n,
            "agent_steps_mean": sum(self.agent_steps) / n,
            "scripted_steps_mean": sum(self.scripted_steps) / n,
            "extra_steps_quartiles": _quartiles(extra),
            "extra_steps_max": max(extra),
            "agent_actions_per_success": {k: round(v / n, 2) for k, v in self.agent_actions.most_common()},
            "scripted_actions_per_success": {k: round(v / n, 2) for k, v in self.scripted_actions.most_common()},
        }


def reworded(policy: Any, old: str, new: str) -> Any:
    """`policy` reading every mission with `old` replaced by `new`; its subgoals as they are."""
    text_key = policy.text_key

    def key(obs, subgoal):
        mission, sub = text_key(obs, subgoal)
        return mission.replace(old, new), sub

    policy.text_key = key
    return policy


STUCK_RUN = 10


def stuck_action(steps: list[tuple]) -> str | None:
    """The action of the episode's longest run of one action on one cell, if it is STUCK_RUN long."""
    best, run, name = 0, 0, None
    for i, (action, cell, _, _) in enumerate(steps):
        run = run + 1 if i and steps[i - 1][:2] == (action, cell) else 1
        if run > best:
            best, name = run, Actions(action).name
    return name if best >= STUCK_RUN else None


def steps_by_subgoal(steps: list[tuple]) -> list[dict[str, Any]]:
    """An episode's (action, cell, faced, subgoal) steps as one entry per subgoal in turn, its
    actions run-length encoded: "forward at (4, 3) x70", "toggle at (6, 1) facing grey box"."""
    out: list[dict[str, Any]] = []
    for action, cell, faced, subgoal in steps:
        if not out or out[-1]["subgoal"] != subgoal:
            out.append({"subgoal": subgoal, "actions": []})
        faced_object = faced is not None and faced.split()[-1] not in ("wall", "door", "goal", "lava")
        text = f"{Actions(action).name} at ({cell[0]}, {cell[1]})" + (f" facing {faced}" if faced_object else "")
        runs = out[-1]["actions"]
        if runs and runs[-1][0] == text:
            runs[-1][1] += 1
        else:
            runs.append([text, 1])
    for entry in out:
        entry["actions"] = [t if n == 1 else f"{t} x{n}" for t, n in entry["actions"]]
    return out


def episode_failures(run_dir: Path, env_id: str, episodes: int, seed: int = 0,
                     mission_replace: tuple[str, str] | None = None, show: int = 0) -> dict[str, Any]:
    from lgrl_trainer.runs.checkpoint import read_run_file
    from lgrl_trainer.runs.policy_agent import PolicyAgent

    policy = PolicyAgent(run_dir, greedy=False, seed=seed)
    if mission_replace is not None:
        policy = reworded(policy, *mission_replace)
    agent = _Watched(policy, closing_in=_ClosingIn())
    planner = LocalPlanner(run_rule_options(read_run_file(run_dir)["settings"]))  # the subgoals it was trained with
    env = gym.make(env_id)
    endings: Counter[str] = Counter()
    cells: list[int] = []
    actions: Counter[str] = Counter()
    by_distance: dict[int, list[int]] = defaultdict(lambda: [0, 0])
    at_timeout: dict[str, dict[str, Counter[str]]] = defaultdict(lambda: {"in_view": Counter(), "distance": Counter()})
    against = _AgainstScripted(planner, agent.inner.cfg.subgoals)
    toggled: Counter[str] = Counter()  # the subgoal at the first box toggled open, failed episodes
    toggled_in_successes = 0
    shown: list[dict[str, Any]] = []
    stuck: Counter[str] = Counter()
    for s in range(seed, seed + episodes):
        env.reset(seed=s)
        distance = nearest_object_distance(env)
        tracker = SubgoalTracker(reward_mode="minigrid", observability=agent.inner.cfg.subgoals)
        result = run_episode(env, s, agent, tracker, planner, run_id=f"failures-{run_dir.name}")
        u = base_env(env)
        how = ending(u.mission, result.success, result.steps, u.max_steps, agent.steps[-1])
        endings[how] += 1
        if how.startswith("timeout on") and (where := subgoal_object_state(env, agent.subgoal)) is not None:
            at_timeout[how]["distance"][str(where[0])] += 1
            at_timeout[how]["in_view"]["yes" if where[1] else "no"] += 1
        if distance is not None:
            by_distance[distance][0] += int(result.success)
            by_distance[distance][1] += 1
        if (box := first_box_toggle(agent.steps)) is not None:
            if result.success:
                toggled_in_successes += 1
            else:
                toggled[box] += 1
        if not result.success:
            if len(shown) < show:
                shown.append({"seed": s, "ending": how, "subgoals": steps_by_subgoal(agent.steps)})
            cells.append(len({cell for _, cell, _, _ in agent.steps}))
            if (name := stuck_action(agent.steps)) is not None:
                stuck[name] += 1
            actions.update(Actions(a).name for a, *_ in agent.steps)
        else:
            against.add(env, s, result.steps, [a for a, *_ in agent.steps])  # replays the seed: last
    env.close()
    return {
        "checkpoint": str(run_dir), "env": env_id, "episodes": episodes, "seed": seed,
        "mission_replace": "=".join(mission_replace) if mission_replace else None,
        "success_rate": endings["success"] / episodes,
        "endings": dict(endings.most_common()),
        "failures_distinct_cells_mean": sum(cells) / len(cells) if cells else None,
        "failures_actions": dict(actions.most_common()),
        "failures_stuck_on_one_action": dict(stuck.most_common()),
        "success_by_start_distance": {str(d): f"{w}/{n}" for d, (w, n) in sorted(by_distance.items())},
        "timeouts_object_at_the_end": {
            how: {"in_view": dict(v["in_view"]), "distance": dict(sorted(v["distance"].items(), key=lambda kv: int(kv[0])))}
            for how, v in sorted(at_timeout.items())
        },
        "boxes_toggled_open": {"failures": sum(toggled.values()), "successes": toggled_in_successes,
                               "failures_by_subgoal": dict(toggled.most_common())},
        "successes_against_scripted": against.report(),
        "closing_in_on_a_visible_object": agent.closing_in.report(),
        **({"failed_episodes": shown} if show else {}),
    }


def parse_replace(text: str | None) -> tuple[str, str] | None:
    """`OLD=NEW` as (OLD, NEW); a ValueError that says what is wrong otherwise."""
    if text is None:
        return None
    old, sep, new = text.partition("=")
    if not sep or not old.strip():
        raise ValueError(f"--mission-replace {text!r}: expected OLD=NEW, e.g. box=ball")
    return old, new


def run(checkpoint: str, env: str, episodes: int, seed: int, json_out: str | None,
        mission_replace: tuple[str, str] | None = None, show: int = 0) -> int:
    from lgrl_trainer.rl.config import resolve_env_id

    report = episode_failures(Path(checkpoint), resolve_env_id(env), episodes, seed, mission_replace, show)
    text = json.dumps(report, indent=2)
    print(text)
    if json_out:
        Path(json_out).parent.mkdir(parents=True, exist_ok=True)
        Path(json_out).write_text(text + "\n")
    return 0
