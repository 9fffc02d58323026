"""`experiments transfer`: the keycorridor experiment under one of our protocols (tuned, fine, ...),
whose settings and tables live in lgrl_trainer.tools.transfer; this module drives its runs and
evaluations."""

from __future__ import annotations

import json
import logging
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING

from lgrl_trainer.rl.config import METHODS
from lgrl_trainer.tools.experiments.keycorridor import keycorridor_rows
from lgrl_trainer.tools.experiments.publish import _finish, _plot_curves
from lgrl_trainer.tools.experiments.settings import (
    BACKENDS,
    PAPER_TABLE2,
    RETENTION_ENVS,
    SMALL_TRAIN_ARGS,
    TABLE2_ENVS,
    Settings,
)
from lgrl_trainer.tools.experiments.tasks import EvalBatch, TrainRun, _trainer_cmd, planner_for
from lgrl_trainer.tools.json_files import write_json

if TYPE_CHECKING:  # lgrl_trainer.tools.transfer imports torch: loaded when a protocol runs
    from lgrl_trainer.tools.transfer import Protocol

log = logging.getLogger(__name__)

PROTOCOL_NAMES = ("tuned", "fine", "teachers", "larger", "mixed", "mixed-3m", "mixed-goto8x8", "mixed-goto8x8-rec16",
                  "mixed-goto8x8-rec16-3m", "s3r3-weighted", "s3r3-weighted-2m", "paper")  # lgrl_trainer.tools.transfer.PROTOCOLS' keys, without importing torch


def transfer_runs(s: Settings, protocol: "Protocol", methods: Sequence[str] | None = None) -> list[TrainRun]:
    """The protocol's runs of `methods` (default: --methods)."""
    from lgrl_trainer.tools import transfer

    transfer.check_zero_shot(protocol.stages)
    agents_dir = s.results / "agents" / protocol.experiment
    return [
        TrainRun(f"{protocol.experiment}/{a.name}", agents_dir / a.name,
                 [*protocol.stage_args(s.results / "agents", a, s.curriculum_threshold),
                  "--method", a.method, "--seed", str(a.seed), "--threads", "1", *protocol.train_args,
                  *(SMALL_TRAIN_ARGS if s.small else [])], s.frames)
        for a in transfer.agents(list(s.methods if methods is None else methods), protocol)
    ]


def transfer_evals(s: Settings, run: TrainRun, protocol: "Protocol") -> list[EvalBatch]:
    from lgrl_trainer.tools import transfer

    out = s.results / "keycorridor" / protocol.name / "eval"
    name = run.run_dir.name
    extra = {"method": name.rsplit("-s", 1)[0], "experiment": protocol.experiment, "protocol": protocol.label}
    batch = s.eval_batch or transfer.EVAL_BATCH
    batches = []
    for backend in BACKENDS:
        envs = {str(out / f"{name}_{short}_{backend}.json"): env for short, env in TABLE2_ENVS.items()}
        noisy = {"noisy_error_rate": s.noisy_error_rate} if backend == "noisy-rule" else {}
        batches.append(EvalBatch(f"eval/{name}/{backend}", run.run_dir, envs, backend, s.episodes, extra | noisy,
                                 after=run, batch=batch))
    kept = {str(out / f"{name}_{short}_rule.json"): env for short, env in RETENTION_ENVS.items()}
    batches.append(EvalBatch(f"eval/{name}/retention", run.run_dir, kept, "rule", s.episodes, extra | {"retention": True},
                             after=run, batch=batch))
    return batches


def run_transfer(s: Settings, protocol_name: str = "tuned", check: bool = False, frames: int | None = None) -> int:
    """Train, evaluate and publish a protocol's runs; `frames`: the budget the user gave (None: the
    protocol's own where it has one, else the experiment's default in `s`)."""
    from lgrl_trainer.tools import transfer

    protocol = transfer.PROTOCOLS[protocol_name]
    if frames is None and protocol.frames is not None and not s.small:
        s = replace(s, frames=protocol.frames)
    runs = transfer_runs(s, protocol)
    results = s.results / "keycorridor" / protocol.name
    planner_data = s.runs / "transfer" / ("planner-data" if protocol is transfer.TUNED else f"planner-data-{protocol.name}")
    planner_env = dict(protocol.planner_env)
    if check:
        with planner_for(s, planner_data, s.noisy_error_rate, env=planner_env) as url:
            problems = transfer.check_published(sorted((results / "eval").glob("*.json")), _trainer_cmd(), url)
        for p in problems:
            log.error("%s", p)
        log.info("re-evaluated the published agents: %s", "every figure re-made" if not problems else f"{len(problems)} differences")
        return 1 if problems else 0
    tasks = [t for run in runs for t in (run, *transfer_evals(s, run, protocol))]
    failed: list[str] = []
    if not s.publish_only:
        needed = any(not t.done for t in tasks)
        with planner_for(s, planner_data, s.noisy_error_rate, needed, env=planner_env) as url:
            failed = s.tasks_runner().run(tasks, url)
    if s.dry_run:
        return 0
    # The tables and curves cover every method's runs: a pass that trained only some (--methods)
    # must not drop the others' rows.
    runs = transfer_runs(s, protocol, METHODS)
    for run in runs:
        if run.done and transfer.slim_checkpoint(run.run_dir):
            log.info("%s: published without its optimizer state", run.run_dir)
    logs = {r.run_dir.name: r.run_dir / "log.csv" for r in runs if (r.run_dir / "log.csv").exists()}
    curves: dict[str, list[Path]] = {}
    for name, path in logs.items():
        curves.setdefault(name.rsplit("-s", 1)[0], []).append(path)
    if curves:
        _plot_curves(results, curves, f"KeyCorridor curriculum, {protocol.label}", s.plot_min_episodes)
    paper_rows = keycorridor_rows(s.results / "keycorridor") + keycorridor_rows(s.results / "keycorridor", tuple(RETENTION_ENVS), ("rule",))
    table = transfer.tuned_table(results / "eval", paper_rows, protocol) | {"runs": [r.status() for r in runs]}
    write_json(results / "table.json", table)
    (results / "table.md").write_text(transfer.tuned_markdown(table, PAPER_TABLE2, _earlier_tables(s, protocol)))
    return _finish(protocol.experiment, failed, runs, results, s.publish_only, evals=[t for t in tasks if isinstance(t, EvalBatch)])


def _earlier_tables(s: Settings, protocol: "Protocol") -> list[dict]:
    """The tables of the protocols before `protocol` that are published, for its rows beside theirs."""
    from lgrl_trainer.tools import transfer

    names = list(transfer.PROTOCOLS)
    paths = [s.results / "keycorridor" / n / "table.json" for n in names[: names.index(protocol.name)]]
    return [json.loads(p.read_text()) for p in paths if p.exists()]
