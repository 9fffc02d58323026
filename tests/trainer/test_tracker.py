"""The subgoal tracker over short scripted episodes."""

from __future__ import annotations

import gymnasium as gym
import minigrid  # noqa: F401  (registers the envs)
import numpy as np
import pytest
from minigrid.core.actions import Actions as A

from lgrl_shared.grammar import make_subgoal
from lgrl_trainer.grounding.rewards import minigrid_reward
from lgrl_trainer.grounding.tracker import SubgoalTracker

EXACT = {"abs": 1e-12}

# DoorKey-5x5, seed 0 (x east, y south):   #####
#   agent (1, 3) facing west,              #.D.#   door (2, 1) yellow, locked
#   yellow key (1, 2) to its right,        #K#.#   key (1, 2)
#   goal (3, 3).                           #<#G#   goal (3, 3)
SEARCH = make_subgoal("search", "key", "yellow")
PICK = make_subgoal("pick_up", "key", "yellow")
OPEN = make_subgoal("open", "door", "yellow")
GOAL = make_subgoal("go_to", "goal")
PLAN = [SEARCH, PICK, OPEN, GOAL]
ACTIONS = [A.right, A.pickup, A.forward, A.forward, A.right, A.toggle, A.forward, A.forward, A.right, A.forward, A.forward]
MAX_STEPS = 250


class ScriptedPlanner:
    """The test's planner: answers with the rest of a fixed plan, less what is done."""

    def __init__(self, plan):
        self.plan = plan

    def answer(self, tracker: SubgoalTracker) -> None:
        while tracker.needs_plan:
            rest = self.plan[len(tracker.history):]
            tracker.set_plan(rest[0], rest)


def run_doorkey(tracker: SubgoalTracker):
    env = gym.make("MiniGrid-DoorKey-5x5-v0")
    obs, _ = env.reset(seed=0)
    tracker.reset(env, obs)
    planner = ScriptedPlanner(PLAN)
    planner.answer(tracker)
    steps = []
    for action in ACTIONS:
        obs, r, term, trunc, _ = env.step(action)
        st = tracker.step(env, obs, r, term, trunc)
        steps.append((st, tracker.subgoal_text))
        if st.needs_plan:
            planner.answer(tracker)
    return env, steps


@pytest.mark.parametrize("observability", ["full", "partial"])
def test_lgrl_rewards_on_scripted_doorkey(observability):
    tracker = SubgoalTracker(reward_mode="lgrl", observability=observability)
    env, steps = run_doorkey(tracker)
    # search already held at step 0: completed (i=1 of n=4) but unpaid; then i = 2, 3, 4 of n = 4
    expected = [0, 0.124, 0, 0, 0, 0.123, 0, 0, 0, 0, 0.489 + 0.12225]
    assert [st.reward for st, _ in steps] == pytest.approx(expected, **EXACT)
    assert [st.completed for st, _ in steps] == [None, PICK, None, None, None, OPEN, None, None, None, None, GOAL]
    assert [st.needs_plan for st, _ in steps] == [False, True, False, False, False, True] + [False] * 5
    assert [text for _, text in steps[:2]] == ["pick up the yellow key", ""]
    assert steps[2][1] == "open the yellow door" and steps[6][1] == "go to the goal"
    last = steps[-1][0]
    assert last.success and last.subgoals_done == 4 and last.episode_steps == 11
    assert tracker.history == PLAN
    assert tracker.planner_calls == 4
    assert tracker.done and not tracker.needs_plan and tracker.subgoal is None
    # the episode's return: r_m + (1/n) sum_i r_i with n = 4, less the unpaid instant search
    assert sum(st.reward for st, _ in steps) == pytest.approx(0.489 + (0.496 + 0.492 + 0.489) / 4, **EXACT)


def test_minigrid_mode_keeps_the_env_reward_but_tracks_subgoals():
    tracker = SubgoalTracker(reward_mode="minigrid", observability="full")
    env, steps = run_doorkey(tracker)
    assert [st.reward for st, _ in steps] == pytest.approx([0.0] * 10 + [minigrid_reward(True, 11, MAX_STEPS)], **EXACT)
    assert steps[-1][0].reward == pytest.approx(0.9604, **EXACT)
    assert [st.completed for st, _ in steps if st.completed] == [PICK, OPEN, GOAL]
    assert tracker.history == PLAN


def test_truncated_episode_pays_no_mission_reward():
    env = gym.make("MiniGrid-DoorKey-5x5-v0", max_steps=3)
    obs, _ = env.reset(seed=0)
    tracker = SubgoalTracker(reward_mode="lgrl")
    tracker.reset(env, obs)
    tracker.set_plan(PICK, [PICK, OPEN, GOAL])
    rewards = []
    for action in (A.left, A.left, A.left):
        obs, r, term, trunc, _ = env.step(action)
        st = tracker.step(env, obs, r, term, trunc)
        rewards.append(st.reward)
    assert trunc and not st.success and not st.needs_plan
    assert rewards == [0.0, 0.0, 0.0]
    with pytest.raises(RuntimeError, match="reset"):
        tracker.step(env, obs, 0.0, False, False)


def test_instant_completion_counts_but_pays_nothing():
    env = gym.make("MiniGrid-DoorKey-5x5-v0")
    obs, _ = env.reset(seed=0)
    tracker = SubgoalTracker(reward_mode="lgrl")
    tracker.reset(env, obs)
    assert tracker.needs_plan and tracker.subgoal_text == ""
    assert tracker.set_plan(SEARCH, [SEARCH, PICK]) is True  # key already in view
    assert tracker.needs_plan and tracker.history == [SEARCH] and tracker.subgoals_done == 1
    assert tracker.set_plan(PICK, [PICK]) is False
    assert tracker.subgoal == PICK and tracker.plan == [PICK]
    obs, r, term, trunc, _ = env.step(A.right)  # face the key: nothing paid for the search
    assert tracker.step(env, obs, r, term, trunc).reward == 0.0
    obs, r, term, trunc, _ = env.step(A.pickup)  # i = 2 of n = 1 + 1: T_2 = T_max
    st = tracker.step(env, obs, r, term, trunc)
    assert st.completed == PICK and st.reward == pytest.approx(0.5 * (1 - 0.5 * 2 / MAX_STEPS) / 2, **EXACT)


def test_repeating_the_subgoal_just_done_holds_it():
    # As in GoToObject, where the agent facing the object must still emit `done`: the planner has
    # nothing new to say, so its repeated go_to is held, shown and never paid again.
    env = gym.make("MiniGrid-DoorKey-5x5-v0")
    obs, _ = env.reset(seed=0)
    tracker = SubgoalTracker(reward_mode="lgrl")
    tracker.reset(env, obs)
    go_key = make_subgoal("go_to", "key", "yellow")
    tracker.set_plan(go_key)
    obs, r, term, trunc, _ = env.step(A.right)  # now facing the key
    st = tracker.step(env, obs, r, term, trunc)
    assert st.completed == go_key and st.needs_plan
    assert st.reward == pytest.approx(0.5 * (1 - 0.5 * 1 / MAX_STEPS), **EXACT)  # i = n = 1, T_1 = T_max
    assert tracker.set_plan(go_key) is False
    assert tracker.held and not tracker.needs_plan and tracker.subgoal_text == "go to the yellow key"
    for action in (A.left, A.right, A.left, A.right):  # looking away and back pays nothing
        obs, r, term, trunc, _ = env.step(action)
        st = tracker.step(env, obs, r, term, trunc)
        assert st.reward == 0.0 and st.completed is None and not st.needs_plan
    assert tracker.subgoals_done == 1 and tracker.planner_calls == 2
    tracker.reset(env, env.reset(seed=0)[0])
    assert not tracker.held and tracker.needs_plan


def test_partial_world_state_grows_and_full_sees_everything():
    env = gym.make("MiniGrid-DoorKey-5x5-v0")
    obs, _ = env.reset(seed=0)
    partial = SubgoalTracker(observability="partial")
    full = SubgoalTracker(observability="full")
    partial.reset(env, obs)
    full.reset(env, obs)
    first = partial.world_state()
    assert first.observability == "partial" and first.env_id == "MiniGrid-DoorKey-5x5-v0"
    everything = full.world_state()
    assert {(o.type, o.pos) for o in everything.objects} == {("key", (1, 2)), ("door", (2, 1)), ("goal", (3, 3))}
    assert {(o.type, o.visible) for o in everything.objects} == {("key", True), ("door", False), ("goal", False)}
    known = lambda ws: sum(c != "?" for row in ws.cells for c in row)  # noqa: E731
    assert known(first) < known(everything) == 25
    partial.set_plan(PICK)
    for action in (A.right, A.pickup, A.forward, A.forward, A.right):
        obs, r, term, trunc, _ = env.step(action)
        partial.step(env, obs, r, term, trunc)
        if partial.needs_plan:
            partial.set_plan(OPEN)
    later = partial.world_state()
    assert known(later) > known(first)
    assert later.agent.carrying is not None and later.agent.carrying.type == "key"
    assert [(o.type, o.state) for o in later.objects if o.type == "door"] == [("door", "locked")]
    assert later.step == 5


def test_search_subgoal_completes_when_the_object_comes_into_view():
    # UnlockPickup seed 0: agent (3, 3) facing north; the purple box at (8, 1) is behind a locked door.
    env = gym.make("MiniGrid-UnlockPickup-v0")
    obs, _ = env.reset(seed=0)
    tracker = SubgoalTracker(observability="full")
    tracker.reset(env, obs)
    assert tracker.set_plan(make_subgoal("search", "door", "green")) is False  # door (5, 4) is out of view
    obs, r, term, trunc, _ = env.step(A.right)  # face east: the door is ahead to the right
    st = tracker.step(env, obs, r, term, trunc)
    assert st.completed is not None and st.completed.text == "search for the green door"
    assert tracker.set_plan(make_subgoal("search", "box", "purple")) is False


def test_contract_errors_say_what_is_wrong():
    env = gym.make("MiniGrid-DoorKey-5x5-v0")
    obs, _ = env.reset(seed=0)
    tracker = SubgoalTracker()
    with pytest.raises(RuntimeError, match="reset"):
        tracker.step(env, obs, 0.0, False, False)
    with pytest.raises(RuntimeError, match="reset"):
        tracker.world_state()
    tracker.reset(env, obs)
    with pytest.raises(ValueError, match="must start with"):
        tracker.set_plan(PICK, [OPEN, PICK])
    with pytest.raises(ValueError, match="cannot be picked up"):
        tracker.set_plan(make_subgoal("pick_up", "door", "yellow"))
    tracker.set_plan(PICK)
    with pytest.raises(RuntimeError, match="no plan is needed"):
        tracker.set_plan(OPEN)
    with pytest.raises(ValueError, match="egocentric"):
        tracker.reset(env, np.zeros((5, 5, 3), dtype=np.uint8))
    with pytest.raises(ValueError, match="reward_mode"):
        SubgoalTracker(reward_mode="paper")
    with pytest.raises(ValueError, match="max_subgoals"):
        SubgoalTracker(max_subgoals=1000)


def test_base_method_never_asks_the_planner():
    env = gym.make("MiniGrid-DoorKey-5x5-v0")
    obs, _ = env.reset(seed=0)
    tracker = SubgoalTracker(reward_mode="minigrid", planning=False)
    tracker.reset(env, obs)
    assert not tracker.needs_plan
    for action in ACTIONS:
        obs, r, term, trunc, _ = env.step(action)
        st = tracker.step(env, obs, r, term, trunc)
        assert not st.needs_plan and st.reward == r
    assert st.success and tracker.subgoals_done == 0


def test_a_planner_that_keeps_answering_done_subgoals_is_cut_off():
    env = gym.make("MiniGrid-DoorKey-5x5-v0")
    obs, _ = env.reset(seed=0)
    tracker = SubgoalTracker(max_subgoals=5)
    tracker.reset(env, obs)
    wall = make_subgoal("search", "wall")  # alternating, so never a repeat of the last one
    answers = 0
    while tracker.needs_plan:
        assert tracker.set_plan(SEARCH if answers % 2 == 0 else wall) is True
        answers += 1
    assert answers == 5 and tracker.subgoals_done == 5 and tracker.planner_calls == 5


@pytest.mark.parametrize("env_id", ["MiniGrid-UnlockPickup-v0", "MiniGrid-KeyCorridorS3R1-v0", "MiniGrid-GoToObject-8x8-N2-v0"])
def test_vector_env_autoreset_contract(env_id):
    """SyncVectorEnv's next-step autoreset: the done step shows the terminal state; the next
    step() returns the reset observation, which goes to tracker.reset, not tracker.step."""
    venv = gym.vector.SyncVectorEnv([lambda: gym.make(env_id, max_steps=20)])
    obs, _ = venv.reset(seed=1)
    env = venv.envs[0]
    tracker = SubgoalTracker(observability="partial", reward_mode="minigrid")
    tracker.reset(env, obs["image"][0])
    rng = np.random.default_rng(0)
    episodes, prev_done = 0, False
    for _ in range(45):
        if tracker.needs_plan:
            tracker.set_plan(make_subgoal("pick_up", "key"))
        obs, r, term, trunc, _ = venv.step(rng.integers(0, 3, size=1))
        if prev_done:
            assert env.unwrapped.step_count == 0
            tracker.reset(env, obs["image"][0])
            episodes += 1
        else:
            st = tracker.step(env, obs["image"][0], float(r[0]), bool(term[0]), bool(trunc[0]))
            assert st.episode_steps == env.unwrapped.step_count
        prev_done = bool(term[0] or trunc[0])
    assert episodes == 2


def test_plan_failure_defers_the_next_ask_with_backoff() -> None:
    """A world the planner cannot plan for is not sent again on every step: 4, then 8 steps."""
    env = gym.make("MiniGrid-UnlockPickup-v0")
    obs, _ = env.reset(seed=0)
    tracker = SubgoalTracker(reward_mode="lgrl", observability="full")
    tracker.reset(env, obs)
    assert tracker.needs_plan
    assert tracker.plan_failed() == 4
    asked_at = []
    for _ in range(20):
        obs, reward, terminated, truncated, _ = env.step(0)  # turn left: completes nothing
        st = tracker.step(env, obs, reward, terminated, truncated)
        if st.needs_plan:
            asked_at.append(st.episode_steps)
            tracker.plan_failed()
    assert asked_at == [4, 12]


def _facing(env, target: tuple[int, int]) -> None:
    """Put the agent on a free cell next to `target`, facing it."""
    u = env.unwrapped
    for d, (dx, dy) in enumerate([(1, 0), (0, 1), (-1, 0), (0, -1)]):
        x, y = target[0] - dx, target[1] - dy
        if u.grid.get(x, y) is None:
            u.agent_pos, u.agent_dir = (x, y), d
            return
    raise AssertionError(f"no free cell next to {target}")


def test_a_repeated_subgoal_pays_only_once() -> None:
    """Undoing progress (drop the key, pick it up again) must not pay the pick-up twice."""
    env = gym.make("MiniGrid-DoorKey-5x5-v0")
    env.reset(seed=0)
    u = env.unwrapped
    key_pos = next((x, y) for x in range(u.width) for y in range(u.height)
                   if u.grid.get(x, y) is not None and u.grid.get(x, y).type == "key")  # fmt: skip
    _facing(env, key_pos)
    obs = u.gen_obs()
    tracker = SubgoalTracker(reward_mode="lgrl", observability="full")
    tracker.reset(env, obs)
    pick, drop = make_subgoal("pick_up", "key", "yellow"), make_subgoal("drop", "key", "yellow")
    rest = [make_subgoal("open", "door", "yellow"), make_subgoal("go_to", "goal")]
    rewards = []
    for subgoal, action in [(pick, A.pickup), (drop, A.drop), (pick, A.pickup)]:
        assert not tracker.set_plan(subgoal, [subgoal, *rest])
        obs, reward, terminated, truncated, _ = env.step(action)
        st = tracker.step(env, obs, reward, terminated, truncated)
        assert st.completed == subgoal
        rewards.append(st.reward)
    assert rewards[0] > 0 and rewards[1] > 0
    assert rewards[2] == 0.0
    assert tracker.subgoals_done == 3


@pytest.mark.parametrize("env_id", ["MiniGrid-GoToDoor-5x5-v0", "MiniGrid-GoToObject-6x6-N2-v0"])
def test_a_subgoal_equal_to_a_done_mission_is_paid_with_the_mission(env_id: str) -> None:
    """GoToDoor's one subgoal is its mission; it pays on `done`, with the mission, not on arrival
    (paid on arrival, the agent learned to collect it and never press `done`)."""
    from lgrl_trainer.grounding.executor import ScriptedExecutor
    from lgrl_trainer.grounding.rewards import mission_reward, subgoal_reward
    from lgrl_trainer.planning.local_planner import LocalPlanner
    from lgrl_trainer.runs.episodes import run_episode

    env = gym.make(env_id)
    checked = 0
    for seed in range(20):
        tracker = SubgoalTracker(reward_mode="lgrl", observability="full", env_id=env_id)
        rewards: list[tuple[float, bool]] = []
        step = tracker.step

        def recording(*args, _step=step, _rewards=rewards):
            st = _step(*args)
            _rewards.append((st.reward, st.completed is not None))
            return st

        tracker.step = recording
        result = run_episode(env, seed, ScriptedExecutor("full"), tracker, LocalPlanner())
        assert result.success
        if not any(completed for _, completed in rewards):
            continue  # the agent started at the target: an instant completion, which pays nothing
        t, t_max = result.steps, env.unwrapped.max_steps
        arrival = next(i for i, (_, completed) in enumerate(rewards) if completed)
        assert arrival < len(rewards) - 1, "arrival and done are two steps"
        assert [r for r, _ in rewards[:-1]] == [0.0] * (len(rewards) - 1)
        expected = mission_reward(True, t, t_max) + subgoal_reward(1, 1, t, t_max)
        assert rewards[-1][0] == pytest.approx(expected, **EXACT)
        checked += 1
    assert checked >= 5
