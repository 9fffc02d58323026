"""Issue 18 over minigrid's registry, at CI size: every MiniGrid-/BabyAI- env's missions are read
by the planner or refused with a reason (only Playground, whose mission is empty, and the WFC envs,
which cannot be built here); their words are all in the policy's vocabulary; and the rule planner +
scripted executor succeed on one env of each new family (partial view, seeds 5000+). The full
table is `make coverage` (results/coverage/)."""

from __future__ import annotations

import contextlib
import io

import gymnasium as gym
import minigrid  # noqa: F401
import pytest

from lgrl_shared.missions import UnsupportedMission, parse_mission
from lgrl_shared.vocab import VOCAB
from lgrl_trainer.grounding.executor import ScriptedExecutor
from lgrl_trainer.planning.local_planner import LocalPlanner
from lgrl_trainer.tools.coverage import refusal, registry_envs
from lgrl_trainer.tools.evaluate import evaluate_env

REFUSED = {"MiniGrid-Playground-v0"} | {e for e in registry_envs() if e.startswith("MiniGrid-WFC-")}


def test_every_registered_env_is_read_or_refused_with_a_reason() -> None:
    envs = registry_envs()
    assert len(envs) >= 170
    refused = {}
    for env_id in envs:
        reason = refusal(env_id)
        if reason is not None:
            refused[env_id] = reason
    assert set(refused) == REFUSED
    assert "empty" in refused["MiniGrid-Playground-v0"]
    assert all(r for r in refused.values())


@pytest.mark.parametrize("env_id", [e for e in registry_envs() if e not in REFUSED])
def test_missions_use_only_known_words(env_id: str) -> None:
    env = gym.make(env_id)
    for seed in range(3):
        with contextlib.redirect_stdout(io.StringIO()):  # BabyAI prints its rejection sampling
            env.reset(seed=seed)
        mission = env.unwrapped.mission
        assert VOCAB.unknown_words(mission) == [], mission
        try:
            parse_mission(mission)
        except UnsupportedMission as exc:  # pragma: no cover - the failure message
            pytest.fail(f"{env_id}: {exc}")


# One env of each family the planner did not know before issue 18.
NEW_FAMILIES = [
    "MiniGrid-Empty-8x8-v0", "MiniGrid-FourRooms-v0", "MiniGrid-MultiRoom-N4-S5-v1", "MiniGrid-LavaCrossingS9N1-v0",
    "MiniGrid-SimpleCrossingS9N1-v0", "MiniGrid-LavaGapS6-v0", "MiniGrid-DistShift1-v0", "MiniGrid-Dynamic-Obstacles-8x8-v0",
    "MiniGrid-Fetch-8x8-N3-v0", "MiniGrid-PutNear-6x6-N2-v0", "MiniGrid-RedBlueDoors-6x6-v0", "MiniGrid-LockedRoom-v0",
    "MiniGrid-MemoryS7-v0", "MiniGrid-ObstructedMaze-1Dlhb-v0", "BabyAI-PutNextLocal-v0", "BabyAI-OpenDoorLoc-v0",
    "BabyAI-GoToSeqS5R2-v0", "BabyAI-KeyInBox-v0", "BabyAI-PickupDist-v0", "BabyAI-OpenDoorsOrderN4Debug-v1",
    "BabyAI-UnlockToUnlock-v0", "BabyAI-MoveTwoAcrossS5N2-v0",
]
EPISODES = 10
SEED = 5000  # away from the seeds the planner was developed on (0-99) and the coverage table's (10000+)


@pytest.mark.parametrize("env_id", NEW_FAMILIES)
def test_rule_planner_and_executor_solve_the_new_families(env_id: str) -> None:
    with contextlib.redirect_stdout(io.StringIO()):
        s = evaluate_env(env_id, EPISODES, SEED, "partial", ScriptedExecutor(observability="partial"), LocalPlanner())
    assert s.success_rate >= 0.9, s
