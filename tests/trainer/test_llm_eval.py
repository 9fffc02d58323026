"""The LLM measurement driver's own arithmetic (figures from traces, percentiles, the prompt
summary) and its command line; the real server runs in tests/e2e/test_llm_local.py."""

from __future__ import annotations

import itertools
from pathlib import Path

import pytest

from lgrl_trainer.tools.llm_eval import (
    TABLE_MARK,
    build_parser,
    decision_stats,
    embed_tables,
    main,
    percentile,
    prompt_summary,
)


def _trace(i: int, *, cached: bool = False, valid: bool = True, backend: str = "local", first_bad: bool = False,
           ok: bool = True, latency: float = 1000.0) -> dict:
    errors = ["answer 1 unusable: no final subgoal"] if first_bad else []
    attempt = {"backend": "local", "ok": ok, "errors": errors, "prompt_tokens": 300, "completion_tokens": 12,
               "error": None if ok else "no usable answer after one re-ask: no final subgoal"}
    return {"id": f"t{i}", "cached": cached, "valid": valid, "backend": backend, "latency_ms": latency,
            "attempts": [] if cached else [attempt]}


def test_percentile_interpolates() -> None:
    assert percentile([], 50) is None
    assert percentile([4.0], 95) == 4.0
    assert percentile([1.0, 2.0, 3.0, 4.0], 50) == 2.5
    assert percentile(list(map(float, range(101))), 95) == 95.0


def test_decision_stats_counts_model_calls_only() -> None:
    traces = [
        _trace(0, latency=1000), _trace(1, latency=3000, first_bad=True),
        _trace(2, ok=False, valid=False, latency=5000, first_bad=True),
        _trace(3, cached=True, latency=2),
    ]
    s = decision_stats(traces, "local")
    assert (s["decisions"], s["cached"], s["model_calls"]) == (4, 1, 3)
    assert s["valid_share"] == pytest.approx(2 / 3)
    assert s["first_answer_valid_share"] == pytest.approx(1 / 3)
    assert s["model_share"] == pytest.approx(3 / 4)  # the cached answer is the model's too
    assert s["latency_ms_p50"] == 3000 and s["prompt_tokens_mean"] == 300
    assert s["top_failures"][0] == ("no final subgoal", 2)


def test_decision_stats_under_fallback() -> None:
    fell = {**_trace(5, backend="rule", ok=False, valid=True), "fallbacks": ["local"]}
    s = decision_stats([_trace(4), fell], "local")
    assert s["model_share"] == 0.5 and s["valid_share"] == 0.5


def test_prompt_summary() -> None:
    rows = [
        {"status": 200, "subgoal": "pick up the red key", "rule": "pick up the red key", "first_ok": True, "prompt_tokens": 200, "seconds": 1.0},
        {"status": 200, "subgoal": "go to the red door", "rule": "pick up the red key", "first_ok": False, "prompt_tokens": 400, "seconds": 2.0},
        {"status": 502, "subgoal": None, "rule": "open the red door", "prompt_tokens": 300, "seconds": 3.0},
    ]
    s = prompt_summary(rows)
    assert s["valid_share"] == pytest.approx(2 / 3) and s["rule_agreement"] == pytest.approx(1 / 3)
    assert s["first_answer_valid_share"] == pytest.approx(1 / 3) and s["prompt_tokens_mean"] == 300


def test_command_line_takes_any_checkpoint(tmp_path: Path) -> None:
    args = build_parser().parse_args(["agents", "--checkpoint", str(tmp_path), "--llm-backend", "deepseek", "--episodes", "5"])
    assert args.checkpoint == tmp_path and args.llm_backend == "deepseek" and args.envs[0] == "MiniGrid-KeyCorridorS3R3-v0"
    m = build_parser().parse_args(["measure", "--modes", "json_schema", "--envs", "GoToObj"])
    assert m.modes == ["json_schema"] and m.envs == ["BabyAI-GoToObj-v0"] and m.full_cell == ["json_schema", "compact"]


def test_merge_evals_weights_by_episodes_and_recomputes_the_interval() -> None:
    from lgrl_trainer.tools.evaluate import wilson_interval
    from lgrl_trainer.tools.llm_units import merge_evals

    a = {"env": "E", "episodes": 4, "success_rate": 0.75, "avg_steps": 10.0, "avg_steps_success": 8.0,
         "planner_calls_per_episode": 2.0, "ci95": [0, 1], "planner_errors": 1, "wall_s": 3.0, "seed": 0}
    b = {**a, "episodes": 2, "success_rate": 0.0, "avg_steps": 40.0, "avg_steps_success": None,
         "planner_calls_per_episode": 5.0, "planner_errors": 0, "wall_s": 2.5, "seed": 4}
    m = merge_evals([a, b])
    assert (m["episodes"], m["success_rate"], m["avg_steps"], m["avg_steps_success"]) == (6, 0.5, 20.0, 8.0)
    assert (m["planner_calls_per_episode"], m["planner_errors"], m["wall_s"], m["seed"]) == (3.0, 1, 5.5, 0)
    assert m["ci95"] == list(wilson_interval(3, 6)) and m["env"] == "E"
    assert merge_evals([b])["avg_steps_success"] is None
    with pytest.raises(ValueError, match="no evaluations"):
        merge_evals([])


def test_unit_chunks_cover_the_episodes() -> None:
    from lgrl_trainer.tools.llm_units import Unit

    unit = Unit(out=Path("x.json"), env_id="E", episodes=60, seed=0, backend="rule", planner_env={}, labels={})
    assert unit.chunks() == [(0, 25), (25, 25), (50, 10)]


def test_agents_refuses_a_directory_without_a_checkpoint_before_starting_anything(tmp_path: Path,
                                                                                    capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["agents", "--checkpoint", str(tmp_path / "nope"), "--episodes", "1"])
    assert exc.value.code == 2
    assert "nope: not a trained run directory (no checkpoint.pt)" in capsys.readouterr().err


@pytest.mark.parametrize("settings,rules", [
    ({"door_subgoals": "all", "approach_subgoals": True},
     {"LGRL_PLANNER_RULE_DOOR_SUBGOALS": "all", "LGRL_PLANNER_RULE_APPROACH_SUBGOALS": "true"}),
    ({"door_subgoals": "goal", "approach_subgoals": False}, {}),
])
def test_agent_units_plan_with_the_agents_own_rules_and_name_its_experiment(tmp_path: Path, settings: dict,
                                                                              rules: dict) -> None:
    import json

    from lgrl_trainer.tools.llm_eval import agent_units

    run = tmp_path / "agents" / "keycorridor-fine" / "lgrl-s1"
    run.mkdir(parents=True)
    (run / "run.json").write_text(json.dumps({"run_id": "r", "settings": settings}))
    args = build_parser().parse_args(["agents", "--checkpoint", str(run), "--episodes", "5", "--envs", "GoToObj"])
    units = agent_units(args, "http://127.0.0.1:1")
    assert [u.backend for u in units] == ["rule", "noisy-rule", "local"]
    for u in units:
        assert {k: u.planner_env[k] for k in rules} == rules
        assert not any(k.startswith("LGRL_PLANNER_RULE_") for k in set(u.planner_env) - set(rules))
        assert u.out.name.startswith("keycorridor-fine-lgrl-s1__")


def test_chunk_episodes_reaches_every_unit_and_a_bad_one_is_refused(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from lgrl_trainer.tools.llm_eval import measure_units

    args = build_parser().parse_args(["measure", "--modes", "off", "--prompts", "compact", "--other-episodes", "12",
                                      "--full-cell", "none,none", "--envs", "GoToObj,UnlockPickup", "--chunk-episodes", "5"])
    units = measure_units(args, "http://127.0.0.1:1")
    assert [u.env_id for u in units] == ["BabyAI-GoToObj-v0", "MiniGrid-UnlockPickup-v0"]
    assert all(u.chunks() == [(0, 5), (5, 5), (10, 2)] for u in units)
    assert build_parser().parse_args(["measure"]).chunk_episodes == 25
    with pytest.raises(SystemExit) as exc:
        build_parser().parse_args(["agents", "--checkpoint", str(tmp_path), "--chunk-episodes", "0"])
    assert exc.value.code == 2 and "--chunk-episodes: must be >= 1, got 0" in capsys.readouterr().err


@pytest.mark.parametrize("command", [["measure"], ["prompts"], ["agents", "--checkpoint", "."]])
def test_threads_of_our_server_are_a_positive_count(command: list[str], capsys: pytest.CaptureFixture[str]) -> None:
    assert build_parser().parse_args(command).threads is None
    assert build_parser().parse_args([*command, "--threads", "1"]).threads == 1
    with pytest.raises(SystemExit) as exc:
        build_parser().parse_args([*command, "--threads", "0"])
    assert exc.value.code == 2 and "--threads: must be >= 1, got 0" in capsys.readouterr().err


def test_embed_tables_replaces_the_marked_copies_only(tmp_path: Path) -> None:
    (tmp_path / "sub").mkdir()
    (tmp_path / "sub" / "t.md").write_text("| a | b |\n|---|---|\n| 1 | 2 |\n")
    readme = tmp_path / "README.md"
    readme.write_text("# R\n\n<!-- table: sub/t.md -->\n| a | b |\n|---|---|\n| 0 | 0 |\n\nprose\n\n| x |\n|---|\n")
    embed_tables(readme)
    assert readme.read_text() == "# R\n\n<!-- table: sub/t.md -->\n| a | b |\n|---|---|\n| 1 | 2 |\n\nprose\n\n| x |\n|---|\n"
    embed_tables(readme)  # idempotent
    assert readme.read_text().count("| 1 | 2 |") == 1
    # a mark right after another copy's rows is found too
    readme.write_text("<!-- table: sub/t.md -->\n| old |\n<!-- table: sub/t.md -->\n| old |\n")
    embed_tables(readme)
    assert readme.read_text() == ("<!-- table: sub/t.md -->\n| a | b |\n|---|---|\n| 1 | 2 |\n" * 2)


def test_embed_tables_names_a_missing_table(tmp_path: Path) -> None:
    readme = tmp_path / "README.md"
    readme.write_text("<!-- table: gone.md -->\n| a |\n")
    with pytest.raises(FileNotFoundError, match="gone.md"):
        embed_tables(readme)
    assert readme.read_text() == "<!-- table: gone.md -->\n| a |\n"  # left as it was


RESULTS = Path(__file__).resolve().parents[2] / "results"


@pytest.mark.parametrize("readme", sorted(RESULTS.glob("**/README.md")), ids=lambda p: str(p.relative_to(RESULTS)))
def test_committed_readmes_carry_their_tables_as_made(readme: Path) -> None:
    """A results README's marked tables are the files' own (`llm_eval tables` copies them)."""
    lines = readme.read_text().splitlines()
    for i, line in enumerate(lines):
        if (mark := TABLE_MARK.match(line)) is None:
            continue
        copy = list(itertools.takewhile(lambda x: x.startswith("|"), lines[i + 1:]))
        assert copy == (readme.parent / mark["file"]).read_text().splitlines(), f"{readme}: the copy of {mark['file']} is stale"
