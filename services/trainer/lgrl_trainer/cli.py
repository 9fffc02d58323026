"""`lgrl-trainer`: the worker command. Each subcommand lives in its own module, which owns
`add_arguments(parser)` and `run(args) -> int`; modules are imported only when their
subcommand runs, so `lgrl-trainer --help` stays fast."""

from __future__ import annotations

import argparse
import importlib
import sys

from lgrl_trainer.logging_setup import configure_logging

SUBCOMMANDS: dict[str, tuple[str, str]] = {
    "train": ("lgrl_trainer.runs.train", "train an agent (PPO) with subgoals from the planner"),
    "eval": ("lgrl_trainer.tools.evaluate", "evaluate an agent or the planner alone (--agent scripted)"),
    "bench": ("lgrl_trainer.tools.bench", "throughput figures: env, rollout, training, planner"),
    "visualize": ("lgrl_trainer.tools.visualize", "one episode as a GIF, the mission and the current subgoal on each frame"),
    "plot": ("lgrl_trainer.tools.plot", "learning curves (mean and spread over seeds against frames) as PNG + CSV"),
    "latency-proxy": ("lgrl_trainer.tools.latency_proxy", "a forwarding proxy that delays each planner request (bench, tests)"),
    "coverage": ("lgrl_trainer.tools.coverage", "rule planner + scripted executor on every MiniGrid-/BabyAI- env: results/coverage/"),
    "soak": ("lgrl_trainer.tools.soak.command", "load test: one planner, N trainer workers and a load generator; failures, latency, planner RSS"),
}


def _chosen(argv: list[str]) -> str | None:
    """The subcommand named on the command line, found without importing any module."""
    return next((a for a in argv if a in SUBCOMMANDS), None)


class _OneLineParser(argparse.ArgumentParser):
    """argparse's errors as one line on stderr, exit code 2 (its default prints the usage first)."""

    def error(self, message: str) -> None:  # type: ignore[override]  (NoReturn in typeshed)
        self.exit(2, f"{self.prog}: error: {message} (see --help)\n")


def build_parser(argv: list[str] | None = None) -> argparse.ArgumentParser:
    """The parser; only the chosen subcommand's module is imported (torch is slow to import)."""
    chosen = _chosen(sys.argv[1:] if argv is None else argv)
    parser = _OneLineParser(
        prog="lgrl-trainer", description="LGRL trainer worker: train, evaluate, benchmark and replay agents."
    )
    parser.add_argument("--log-level", default="INFO", help="logging level (default INFO)")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name, (module_name, help_text) in SUBCOMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        p.set_defaults(_module=module_name)
        if name == chosen:
            importlib.import_module(module_name).add_arguments(p)
    return parser


def main(argv: list[str] | None = None) -> int:
    from lgrl_trainer.runs.usage import EXIT_USAGE, UsageError

    args = build_parser(argv).parse_args(argv)
    try:
        configure_logging(args.log_level)
    except ValueError:
        print(f"lgrl-trainer: error: unknown --log-level {args.log_level!r}; use DEBUG, INFO, WARNING or ERROR", file=sys.stderr)
        return EXIT_USAGE
    try:
        return int(importlib.import_module(args._module).run(args) or 0)
    except UsageError as exc:  # the user's mistake: one line, no traceback
        print(f"lgrl-trainer {args.command}: {exc}", file=sys.stderr)
        return EXIT_USAGE


if __name__ == "__main__":
    sys.exit(main())
