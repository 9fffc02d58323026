"""An older checkpoint, trained before the vocabulary grew, still loads: the words it never had
read as <unk> (as they did for it), and the agent says which it meets. Made here by cutting a
fresh checkpoint's embedding back to an older, shorter vocabulary (ids are only ever appended)."""

from __future__ import annotations

import logging
from pathlib import Path

import pytest
import torch

from lgrl_shared.vocab import UNK_ID, VOCAB
from lgrl_trainer.cli import main
from lgrl_trainer.planning.local_planner import LocalPlanner
from lgrl_trainer.runs.checkpoint import CHECKPOINT_NAME, EMBEDDING_KEY, check_vocab, load_checkpoint
from lgrl_trainer.runs.policy_agent import PolicyAgent
from lgrl_trainer.tools import evaluate

NEWER = 4  # the last four words (matching, at, end, hallway: Memory's mission) "came later"


@pytest.fixture(scope="module")
def old_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    run_dir = tmp_path_factory.mktemp("vocab") / "run"
    rc = main(["train", "--env", "MiniGrid-DoorKey-5x5-v0", "--method", "lgrl", "--frames", "256", "--num-envs", "8",
               "--rollout-len", "32", "--no-concurrent", "--no-tensorboard", "--run-dir", str(run_dir)])  # fmt: skip
    assert rc == 0
    path = run_dir / CHECKPOINT_NAME
    payload = torch.load(path, map_location="cpu", weights_only=False)
    rows = len(VOCAB) - NEWER
    payload["model"][EMBEDDING_KEY] = payload["model"][EMBEDDING_KEY][:rows].clone()
    payload["vocab"] = {"version": "lgrl-vocab-v0", "fingerprint": VOCAB.prefix_fingerprint(rows)}
    torch.save(payload, path)
    return run_dir


def test_an_older_checkpoint_loads_and_names_the_words_it_lacks(old_run: Path, caplog: pytest.LogCaptureFixture) -> None:
    with caplog.at_level(logging.WARNING):
        agent = PolicyAgent(old_run)
    assert "lgrl-vocab-v0" in caplog.text and "matching, at, end, hallway" in caplog.text
    weights = agent.model.word_embedding.weight.detach()
    assert weights.shape[0] == len(VOCAB)
    assert torch.equal(weights[-NEWER:], weights[UNK_ID].expand(NEWER, -1))  # new words read as <unk>


def test_it_says_which_unknown_words_it_meets(old_run: Path, caplog: pytest.LogCaptureFixture) -> None:
    agent = PolicyAgent(old_run)
    with caplog.at_level(logging.WARNING):
        evaluate.evaluate_env("MiniGrid-MemoryS7-v0", 1, 0, "full", agent, LocalPlanner(), agent_name="policy")
        agent.encode_text(("teleport to the red key", ""))
    assert agent.unknown_words == {"teleport"}  # Memory's words are in this build's vocabulary
    assert "'teleport'" in caplog.text and caplog.text.count("'teleport'") == 1


def test_another_vocabulary_or_a_resume_is_refused(old_run: Path) -> None:
    payload = load_checkpoint(old_run)
    with pytest.raises(ValueError, match="would mean other words"):
        check_vocab(payload, old_run, allow_growth=False)
    payload["vocab"]["fingerprint"] = "0123456789abcdef"
    with pytest.raises(ValueError, match="would mean other words"):
        check_vocab(payload, old_run)
