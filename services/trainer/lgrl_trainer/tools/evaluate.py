"""`lgrl-trainer eval`: success rate and average steps of an agent over seeded episodes.

    lgrl-trainer eval --env ENV[,ENV...] --episodes N --agent scripted
        [--observability full|partial] [--seed S] [--json OUT] [--planner-url URL] [--backend NAME]

Episodes use seeds S .. S+N-1, the same for every env. `--agent scripted` follows the planner's
subgoals with the shortest-path executor (lgrl_trainer.grounding.executor), so it measures the planner
alone; the planner is the rule backend in-process unless `--planner-url` names a service.

Average steps are over all episodes, failures counted with the steps they ran (the paper's
"average steps"); `avg_steps_success` is over successful episodes only. `ci95` is the Wilson
95% interval of the success rate.

`--json OUT` writes, for one env, one object with at least {"env", "episodes", "success_rate",
"avg_steps"} (DESIGN.md) plus "observability", "seed", "agent", "backend",
"planner_calls_per_episode", "avg_steps_success", "ci95", "planner_errors", "wall_s"; for
several envs, {"results": [one such object per env]}.

Agents are built by `make_agent`: the seam where a trained policy (`--checkpoint RUN_DIR`) joins
the scripted executor; anything with the lgrl_trainer.runs.episodes.Agent interface fits.

A slow planner (another host, an LLM at seconds per decision) sets the pace only through its
throughput: `--agent scripted --lanes N` (default 16 with --planner-url) and `--batch N` keep N
episodes going at once (`drive_lanes`). Each episode waits for its own answers, as one at a time
does, while the others act, and the requests of all waiting episodes go to the planner together
(one batch per round, several batches in flight). Results do not depend on N or on the planner's
speed: the scripted agent is deterministic and every batched episode samples with its own
generator. A policy evaluated one episode at a time (`--checkpoint` without --batch) draws from
one generator for all episodes, as the committed evaluations were made, so it runs one lane.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import time
from collections.abc import Callable, Generator, Iterator
from dataclasses import asdict, dataclass
from pathlib import Path

import gymnasium as gym
import minigrid  # noqa: F401  (registers the MiniGrid and BabyAI envs)

from lgrl_planner.backends.rule import DEFAULT_RULES, DOOR_SUBGOALS, RuleOptions
from lgrl_shared.schemas import PlanRequest

from lgrl_trainer.grounding.executor import ScriptedExecutor
from lgrl_trainer.grounding.observation import install_fast_obs
from lgrl_trainer.grounding.tracker import SubgoalTracker
from lgrl_trainer.planning.async_planning import PlanPipe
from lgrl_trainer.planning.interface import Planner
from lgrl_trainer.planning.local_planner import run_rule_options
from lgrl_trainer.planning.planner_client import warn_if_service_rules_differ
from lgrl_trainer.runs.episodes import ActionRequest, Agent, EpisodeResult, episode_steps, run_episode
from lgrl_trainer.runs.progress import ProgressBar, add_progress_argument, wanted
from lgrl_trainer.runs.usage import UsageError, check_env_ids, check_plannable, check_run_dir

log = logging.getLogger(__name__)

AGENTS = ("scripted",)
EVAL_MAX_IN_FLIGHT = 8  # planner batches out at once for the lanes of one evaluation
DEFAULT_LANES_REMOTE = 16  # scripted episodes in flight against a planner service


@dataclass
class EvalSummary:
    env: str
    episodes: int
    success_rate: float
    avg_steps: float
    avg_steps_success: float | None
    planner_calls_per_episode: float
    ci95: tuple[float, float]
    observability: str
    seed: int
    agent: str
    backend: str
    planner_errors: int
    wall_s: float


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--env", required=True, help="env id, or several separated by commas")
    parser.add_argument("--episodes", type=int, default=100, help="episodes per env (default 100)")
    parser.add_argument("--agent", choices=AGENTS, default="scripted", help="scripted: shortest-path executor")
    parser.add_argument("--observability", choices=("full", "partial"), default="full",
                        help="what the planner and the executor see (default full)")
    parser.add_argument("--seed", type=int, default=0, help="first seed (default 0)")
    parser.add_argument("--json", type=Path, default=None, help="write the results as JSON to this file")
    parser.add_argument("--planner-url", default=None, help="planner service URL (default: rule backend in-process)")
    parser.add_argument("--backend", default=None, help="backend the planner service should use")
    parser.add_argument("--door-subgoals", choices=DOOR_SUBGOALS, default=None,
                        help="the in-process rule planner's closed doors as subgoals: on missions to a goal square "
                             "only, or on all (default: the --checkpoint run's own setting, else goal; a planner "
                             "service's LGRL_PLANNER_RULE_DOOR_SUBGOALS decides for --planner-url)")
    parser.add_argument("--approach-subgoals", action=argparse.BooleanOptionalAction, default=None,
                        help="the in-process rule planner's \"go to X\" before each \"pick up X\" (default: the "
                             "--checkpoint run's own setting, else off; LGRL_PLANNER_RULE_APPROACH_SUBGOALS for a service)")
    parser.add_argument("--checkpoint", default=None, metavar="RUN_DIR", help="evaluate the trained policy of this run dir (replaces --agent)")
    parser.add_argument("--lanes", type=int, default=None, metavar="N",
                        help=f"--agent scripted: N episodes at once, each waiting for its own planner answers while "
                             f"the others act (same results for any N; default {DEFAULT_LANES_REMOTE} with --planner-url, else 1)")
    parser.add_argument("--batch", type=int, default=1, metavar="N",
                        help="with --checkpoint: N episodes in lockstep, one batched policy forward per step, each "
                             "episode sampling with its own generator (results do not depend on N). Default 1: one "
                             "episode at a time, one generator for all, as the committed evaluations were made")
    mode = parser.add_mutually_exclusive_group()
    mode.add_argument("--greedy", dest="greedy", action="store_true", default=False, help="policy: most likely action")
    mode.add_argument("--sample", dest="greedy", action="store_false", help="policy: sample actions as in training (default)")
    parser.add_argument("--temperature", type=float, default=1.0, metavar="T",
                        help="policy, sampled: draw from softmax(logits / T); below 1 sharpens the policy towards its "
                             "most likely action (default 1.0, as in training and in every committed evaluation)")
    add_progress_argument(parser)


def wilson_interval(successes: int, n: int, z: float = 1.959964) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion (95% for the default z)."""
    if n <= 0:
        return (0.0, 1.0)
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return (max(0.0, centre - half), min(1.0, centre + half))


def make_agent(args: argparse.Namespace, observability: str) -> Agent:
    """The agent under evaluation. A trained policy (`--checkpoint`) is added here."""
    if getattr(args, "checkpoint", None):
        from lgrl_trainer.runs.policy_agent import PolicyAgent

        return PolicyAgent(args.checkpoint, greedy=args.greedy, seed=args.seed, temperature=args.temperature)
    if args.agent == "scripted":
        return ScriptedExecutor(observability=observability)
    raise ValueError(f"unknown agent {args.agent!r}; choose one of {', '.join(AGENTS)}")


def make_planner(planner_url: str | None, rules: RuleOptions = DEFAULT_RULES) -> Planner:
    """The in-process rule planner (with its `rules` options), or a client of the service at
    `planner_url` (whose own settings decide)."""
    if planner_url is None:
        from lgrl_trainer.planning.local_planner import LocalPlanner

        return LocalPlanner(rules)
    try:
        from lgrl_trainer.planning.planner_client import HttpPlanner
    except ImportError as exc:
        raise SystemExit(f"--planner-url needs lgrl_trainer.planning.planner_client.HttpPlanner, which cannot be imported: {exc}")
    return HttpPlanner(planner_url)


def make_pipe(planner_url: str | None, rules: RuleOptions = DEFAULT_RULES) -> PlanPipe:
    """Planner batches off the evaluation loop: one client per worker thread."""
    return PlanPipe(lambda: make_planner(planner_url, rules), EVAL_MAX_IN_FLIGHT if planner_url else 1)


def drive_lanes(
    begin: Callable[[int, int], Generator],
    seeds: Iterator[int],
    lanes: int,
    pipe: PlanPipe,
    act: Callable[[list[tuple[int, ActionRequest]]], list[int]],
    on_episode: Callable[[EpisodeResult], None] | None = None,
) -> list[EpisodeResult]:
    """Episodes in `lanes` at once (`begin(lane, seed)` gives an episode_steps generator; a lane
    whose episode ends begins the next seed). Every episode that has its answer acts, all of them
    in one `act` call; the requests of the others go to the planner in one batch per round; the
    loop waits on the planner only when no episode can act. Results in seed order; `on_episode`
    is called with each as it ends."""
    gens: dict[int, Generator] = {}
    items: dict[int, object] = {}  # lane -> the ActionRequest or PlanRequest its episode waits on
    unsent: list[int] = []
    results: list[EpisodeResult] = []

    def put(lane: int, item: object) -> None:
        items[lane] = item
        if isinstance(item, PlanRequest):
            unsent.append(lane)

    def start(lane: int) -> None:
        items.pop(lane, None)
        if (seed := next(seeds, None)) is not None:
            gens[lane] = begin(lane, seed)
            put(lane, next(gens[lane]))

    def advance(lane: int, value: object) -> None:
        try:
            put(lane, gens[lane].send(value))
        except StopIteration as end:
            results.append(end.value)
            if on_episode is not None:
                on_episode(end.value)
            start(lane)

    for lane in range(lanes):
        start(lane)
    while items:
        acting = [(lane, item) for lane, item in items.items() if not isinstance(item, PlanRequest)]
        for (lane, _), action in zip(acting, act(acting) if acting else []):
            advance(lane, action)
        if unsent and pipe.can_send():
            pipe.send([items[lane] for lane in unsent], tag=list(unsent))
            unsent.clear()
        ready = any(not isinstance(item, PlanRequest) for item in items.values())
        for batch in pipe.collect() if ready else pipe.wait_any():
            for lane, answer in zip(batch.tag, batch.results):
                advance(lane, answer)
    return sorted(results, key=lambda r: r.seed)


def _episode_env(env_id: str, observability: str) -> tuple[gym.Env, SubgoalTracker]:
    """An env for evaluation episodes and its subgoal tracker (Minigrid's reward)."""
    env = gym.make(env_id)
    # The trainer's observation, bit for bit Minigrid's: a third of a policy's eval step was gen_obs.
    install_fast_obs(env.unwrapped)
    return env, SubgoalTracker(reward_mode="minigrid", observability=observability, env_id=env_id)


def evaluate_env(
    env_id: str,
    episodes: int,
    seed: int,
    observability: str,
    agent: Agent,
    planner: Planner,
    backend: str | None = None,
    agent_name: str = "scripted",
    lanes: int = 1,
    agent_factory: Callable[[], Agent] | None = None,
    pipe: PlanPipe | None = None,
    on_episode: Callable[[EpisodeResult], None] | None = None,
) -> EvalSummary:
    """Episodes seed .. seed+episodes-1 one at a time, or with `lanes` > 1 that many at once
    (`agent_factory` gives each lane its agent; `pipe` takes the planner requests). `on_episode`
    is called with each episode's result as it ends (the progress bar)."""
    start = time.perf_counter()
    if lanes > 1:
        if agent_factory is None or pipe is None:
            raise ValueError("lanes > 1 needs an agent_factory (one agent per lane) and a PlanPipe")
        results = _lanes_of_agents(env_id, episodes, seed, observability, agent_factory, pipe, backend, lanes, on_episode)
    else:
        env, tracker = _episode_env(env_id, observability)
        try:
            results = []
            for s in range(seed, seed + episodes):
                results.append(run_episode(env, s, agent, tracker, planner, run_id=f"eval-{observability}", backend=backend))
                if on_episode is not None:
                    on_episode(results[-1])
        finally:
            env.close()
    wall = time.perf_counter() - start
    return summarize(env_id, results, observability, seed, agent_name, backend or "rule", wall)


def _lanes_of_agents(env_id: str, episodes: int, seed: int, observability: str, agent_factory: Callable[[], Agent],
                     pipe: PlanPipe, backend: str | None, lanes: int,
                     on_episode: Callable[[EpisodeResult], None] | None = None) -> list[EpisodeResult]:
    n = min(lanes, episodes)
    envs, trackers = map(list, zip(*(_episode_env(env_id, observability) for _ in range(n))))
    agents = [agent_factory() for _ in range(n)]
    run_id = f"eval-{observability}"

    def begin(lane: int, s: int) -> Generator:
        return episode_steps(envs[lane], s, agents[lane], trackers[lane], run_id=run_id, backend=backend)

    def act(acting: list[tuple[int, ActionRequest]]) -> list[int]:
        return [agents[lane].act(envs[lane], *item) for lane, item in acting]

    try:
        return drive_lanes(begin, iter(range(seed, seed + episodes)), n, pipe, act, on_episode)
    finally:
        for env in envs:
            env.close()


def evaluate_env_batched(
    env_id: str,
    episodes: int,
    seed: int,
    observability: str,
    policy,
    planner: Planner | PlanPipe,
    backend: str | None = None,
    slots: int = 32,
    on_episode: Callable[[EpisodeResult], None] | None = None,
) -> EvalSummary:
    """`evaluate_env` for a BatchedPolicy: `slots` episodes at once, one policy forward per
    round for all that have their subgoals (drive_lanes); a slot whose episode ends starts the
    next seed. Each episode samples with its own generator (policy_agent.episode_generator), so
    results depend neither on `slots` nor on when the planner answers. A Planner given in place
    of a PlanPipe answers on one worker thread."""
    n = min(slots, episodes)
    envs, trackers = map(list, zip(*(_episode_env(env_id, observability) for _ in range(n))))
    agents = [policy.slot_agent(i) for i in range(n)]
    pipe = planner if isinstance(planner, PlanPipe) else PlanPipe(lambda: planner, 1)

    def begin(lane: int, s: int) -> Generator:
        agents[lane].episode_seed = s
        return episode_steps(envs[lane], s, agents[lane], trackers[lane], run_id=f"eval-{observability}", backend=backend)

    def act(acting: list[tuple[int, ActionRequest]]) -> list[int]:
        return policy.act([(lane, item[0], item[1]) for lane, item in acting])

    start_t = time.perf_counter()
    try:
        results = drive_lanes(begin, iter(range(seed, seed + episodes)), n, pipe, act, on_episode)
    finally:
        if pipe is not planner:
            pipe.close()
        for env in envs:
            env.close()
    return summarize(env_id, results, observability, seed, "policy", backend or "rule", time.perf_counter() - start_t)


def summarize(
    env_id: str,
    results: list[EpisodeResult],
    observability: str,
    seed: int,
    agent: str,
    backend: str,
    wall_s: float,
) -> EvalSummary:
    n = len(results)
    wins = [r for r in results if r.success]
    lo, hi = wilson_interval(len(wins), n)
    errors = sum(len(r.planner_errors) for r in results)
    for r in results:
        if not r.success:
            log.debug("%s seed %d failed after %d steps; planner errors: %s", env_id, r.seed, r.steps, r.planner_errors[:3])
    return EvalSummary(
        env=env_id,
        episodes=n,
        success_rate=len(wins) / n if n else 0.0,
        avg_steps=sum(r.steps for r in results) / n if n else 0.0,
        avg_steps_success=sum(r.steps for r in wins) / len(wins) if wins else None,
        planner_calls_per_episode=sum(r.planner_calls for r in results) / n if n else 0.0,
        ci95=(round(lo, 4), round(hi, 4)),
        observability=observability,
        seed=seed,
        agent=agent,
        backend=backend,
        planner_errors=errors,
        wall_s=round(wall_s, 3),
    )


def format_table(summaries: list[EvalSummary]) -> str:
    head = f"{'env':<34} {'obs':<7} {'episodes':>8} {'success':>8} {'95% CI':>15} {'avg steps':>9} {'(wins)':>7} {'calls/ep':>8} {'wall s':>7}"
    lines = [head, "-" * len(head)]
    for s in summaries:
        wins = f"{s.avg_steps_success:.2f}" if s.avg_steps_success is not None else "-"
        lines.append(
            f"{s.env:<34} {s.observability:<7} {s.episodes:>8d} {s.success_rate:>8.3f} "
            f"{f'[{s.ci95[0]:.3f}, {s.ci95[1]:.3f}]':>15} {s.avg_steps:>9.2f} {wins:>7} "
            f"{s.planner_calls_per_episode:>8.2f} {s.wall_s:>7.1f}"
        )
    lines.append("avg steps: over all episodes (failures count the steps they ran); (wins): successes only")
    return "\n".join(lines)


def to_json(summaries: list[EvalSummary], checkpoint: str | None = None, temperature: float = 1.0, batch: int = 1) -> dict:
    """The eval JSON: one row, or {"results": rows}. With a trained policy each row also names its
    run dir, the frames it had trained when evaluated (a mid-training checkpoint's differ from
    the finished run's), the --batch it ran with (which decides the draws) and a sampling
    temperature other than 1."""
    fields: dict = {}
    if checkpoint is not None:
        from lgrl_trainer.runs.checkpoint import load_checkpoint

        fields = {"checkpoint": checkpoint, "frames_trained": load_checkpoint(Path(checkpoint))["state"].frames,
                  "batch": batch}
        if temperature != 1.0:
            fields["temperature"] = temperature
    rows = [asdict(s) | fields for s in summaries]
    return rows[0] if len(rows) == 1 else {"results": rows}


def check_args(args: argparse.Namespace) -> tuple[list[str], int]:
    """The env ids to evaluate and the scripted lanes; UsageError (one line, exit 2) for what the user got wrong,
    including envs whose missions the planner cannot read when subgoals are needed."""
    env_ids = check_env_ids(args.env.split(","))
    if args.episodes < 1:
        raise UsageError("--episodes must be at least 1")
    if args.batch < 1 or (args.batch > 1 and not args.checkpoint):
        raise UsageError("--batch must be at least 1, and above 1 only with --checkpoint")
    lanes = args.lanes if args.lanes is not None else (DEFAULT_LANES_REMOTE if args.planner_url and not args.checkpoint else 1)
    if lanes < 1 or (lanes > 1 and args.checkpoint):
        raise UsageError("--lanes must be at least 1, and above 1 only with --agent scripted (a policy one episode at a "
                         "time draws from one generator; use --batch N for a policy)")
    if args.temperature != 1.0:  # every invalid value differs from 1.0
        from lgrl_trainer.runs.policy_agent import check_temperature

        try:
            check_temperature(args.temperature)
        except ValueError as exc:
            raise UsageError(f"--temperature: {exc}") from None
        if not args.checkpoint or args.greedy:
            raise UsageError("--temperature applies to a sampled policy only: give it with --checkpoint, without --greedy")
    if args.checkpoint:
        from lgrl_trainer.rl.config import uses_subgoals
        from lgrl_trainer.runs.checkpoint import read_run_file

        settings = read_run_file(check_run_dir(args.checkpoint, checkpoint=True))["settings"]
        if uses_subgoals(settings.get("method", "base")):
            check_plannable(env_ids)
        trained = run_rule_options(settings)  # the subgoals the agent was trained with
        args.door_subgoals = trained.door_subgoals if args.door_subgoals is None else args.door_subgoals
        args.approach_subgoals = trained.approach if args.approach_subgoals is None else args.approach_subgoals
    else:  # the scripted agent follows the planner's subgoals
        check_plannable(env_ids)
    args.door_subgoals = args.door_subgoals or DEFAULT_RULES.door_subgoals
    args.approach_subgoals = bool(args.approach_subgoals)
    args.rules = RuleOptions(door_subgoals=args.door_subgoals, approach=args.approach_subgoals)
    if args.planner_url:
        warn_if_service_rules_differ(args.planner_url, args.rules.door_subgoals, args.rules.approach,
                                     "the agent's, or --door-subgoals / --approach-subgoals")
    return env_ids, lanes


class _EpisodeBar:
    """The eval's progress bar: episodes of all envs; the current env and its success so far."""

    def __init__(self, total: int) -> None:
        self.bar = ProgressBar(total, "episodes", "episodes/s", description="eval")
        self.env_id, self.done, self.wins = "", 0, 0

    def start_env(self, env_id: str) -> None:
        self.env_id, self.done, self.wins = env_id, 0, 0
        self.bar.advance(0, info=env_id)

    def episode(self, result: EpisodeResult) -> None:
        self.done, self.wins = self.done + 1, self.wins + result.success
        self.bar.advance(1, info=f"{self.env_id} success {self.wins / self.done:.3f}")


def run(args: argparse.Namespace) -> int:
    env_ids, lanes = check_args(args)  # it also settles args.rules
    planner = make_planner(args.planner_url, args.rules)
    pipe = make_pipe(args.planner_url, args.rules) if (lanes > 1 or args.batch > 1) else None
    bar = _EpisodeBar(len(env_ids) * args.episodes) if wanted(getattr(args, "progress", None)) else None
    on_episode = bar.episode if bar is not None else None
    summaries = []
    try:
        for env_id in env_ids:
            if bar is not None:
                bar.start_env(env_id)
            if args.batch > 1:
                from lgrl_trainer.runs.policy_agent import BatchedPolicy

                policy = BatchedPolicy(args.checkpoint, min(args.batch, args.episodes), greedy=args.greedy, seed=args.seed,
                                       temperature=args.temperature)
                summary = evaluate_env_batched(env_id, args.episodes, args.seed, args.observability, policy, pipe,
                                               backend=args.backend, slots=args.batch, on_episode=on_episode)
            else:
                agent = make_agent(args, args.observability)
                summary = evaluate_env(env_id, args.episodes, args.seed, args.observability, agent, planner,
                                       backend=args.backend, agent_name="policy" if args.checkpoint else args.agent,
                                       lanes=lanes, agent_factory=lambda: make_agent(args, args.observability), pipe=pipe,
                                       on_episode=on_episode)
            log.info("%s %s: success %.3f, avg steps %.2f", env_id, args.observability, summary.success_rate, summary.avg_steps)
            summaries.append(summary)
    finally:
        if bar is not None:
            bar.bar.close()
        planner.close()
        if pipe is not None:
            pipe.close()
    print(format_table(summaries))
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(to_json(summaries, args.checkpoint, args.temperature, args.batch), indent=2) + "\n")
    return 0
