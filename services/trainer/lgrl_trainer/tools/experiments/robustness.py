"""`experiments robustness`: one trained agent with noisy-rule subgoals at several error rates."""

from __future__ import annotations

import logging
from contextlib import AbstractContextManager
from pathlib import Path

from lgrl_trainer.rl.config import resolve_env_id
from lgrl_trainer.tools.experiments.settings import DONE_FILE, TABLE2_ENVS, ExperimentError, Settings
from lgrl_trainer.tools.experiments.tasks import EvalBatch, _read_json, _trainer_cmd, planner_for
from lgrl_trainer.tools.json_files import write_json

log = logging.getLogger(__name__)



ROBUSTNESS_ENV = "KeyCorridorS3R3"


def run_robustness(s: Settings, method: str = "lgrl", checkpoint: Path | None = None, env: str = ROBUSTNESS_ENV,
                   check: bool = False) -> int:
    """The agent of `checkpoint` (default: the keycorridor run of `method`) on `env` (a short
    name of TABLE2_ENVS or any alias), subgoals from noisy-rule at each error rate; with `check`,
    each rate's committed evaluation re-made and compared instead (make table)."""
    if checkpoint is None:
        checkpoint = s.runs / "keycorridor" / method
        if not (checkpoint / DONE_FILE).exists() and not s.dry_run:
            raise ExperimentError(f"{checkpoint} has no finished run: run the keycorridor experiment first "
                                  f"(python -m lgrl_trainer.experiments keycorridor{' --small' if s.small else ''})")
    elif not (checkpoint / "checkpoint.pt").exists():
        raise ExperimentError(f"--checkpoint {checkpoint} holds no checkpoint.pt")
    env_id = TABLE2_ENVS.get(env) or resolve_env_id(env)
    results = s.results / "robustness"
    if check:
        return _check_robustness(s, results, method, env)
    failed: list[str] = []
    for rate in s.error_rates:
        out = eval_json(results, method, env, rate)
        batch = EvalBatch(f"robustness/{env}/{rate:g}", checkpoint, {str(out): env_id}, "noisy-rule", s.episodes,
                          {"method": method, "experiment": "robustness", "noisy_error_rate": rate,
                           "checkpoint_dir": str(checkpoint)}, batch=s.eval_batch or 1)
        if batch.done:
            log.info("%s: done, skipped", batch.label)
            continue
        with rate_planner(s, rate) as url:
            failed += s.tasks_runner(jobs=1).run([batch], url)
    if s.dry_run:
        return 0
    write_robustness_table(results, method, s.error_rates, env)
    return 1 if failed else 0


def rate_planner(s: Settings, rate: float) -> AbstractContextManager[str]:
    """The error rate is a planner setting: one planner per rate (answers are cached per rate)."""
    return planner_for(s, s.runs / "robustness" / f"planner-{rate:g}", rate)


def eval_json(results: Path, method: str, env: str, rate: float) -> Path:
    """Where the evaluation of `method`'s agent on `env` at error rate `rate` lives."""
    return results / "eval" / f"{method}_{env}_noisy-rule-{rate:g}.json"


def _check_robustness(s: Settings, results: Path, method: str, env: str) -> int:
    """Re-make each rate's committed evaluation through a planner at that rate, as it was made."""
    from lgrl_trainer.tools.transfer import check_published

    paths = {rate: eval_json(results, method, env, rate) for rate in s.error_rates}
    if missing := [str(p) for p in paths.values() if not p.exists()]:
        raise ExperimentError(f"nothing to check: no {', '.join(missing)}")
    problems: list[str] = []
    for rate, path in paths.items():
        with rate_planner(s, rate) as url:
            problems += check_published([path], _trainer_cmd(), url)
    for p in problems:
        log.error("%s", p)
    log.info("re-evaluated %d error rates: %s", len(paths),
             "every figure re-made" if not problems else f"{len(problems)} differences")
    return 1 if problems else 0


def write_robustness_table(results: Path, method: str, rates: list[float], env: str = ROBUSTNESS_ENV) -> dict:
    rows = []
    for rate in rates:
        data = _read_json(eval_json(results, method, env, rate))
        if data is not None:
            rows.append({"error_rate": rate, "success_rate": data["success_rate"], "avg_steps": data["avg_steps"],
                         "ci95": data.get("ci95"), "episodes": data["episodes"], "frames_trained": data.get("frames_trained")})
    env_id = TABLE2_ENVS.get(env) or resolve_env_id(env)
    table = {"method": method, "env": env_id, "backend": "noisy-rule", "rows": rows}
    name = "table" if env == ROBUSTNESS_ENV else f"table_{env}"
    write_json(results / f"{name}.json", table)
    lines = [f"# Robustness: `{method}` on {env} with subgoals from `noisy-rule`", "",
             "noisy-rule is the rule planner with seeded LLM-like errors (wrong colour, wrong object, skipped step,",
             "unparseable answer) at the given rate: a simulation of an imperfect LLM, not a model.", "",
             "| error rate | success | 95% CI | avg steps | episodes |", "|---|---|---|---|---|"]
    for r in rows:
        ci = f"[{r['ci95'][0]:.3f}, {r['ci95'][1]:.3f}]" if r["ci95"] else "-"
        lines.append(f"| {r['error_rate']:g} | {r['success_rate']:.3f} | {ci} | {r['avg_steps']:.2f} | {r['episodes']} |")
    (results / f"{name}.md").write_text("\n".join(lines) + "\n")
    return table
