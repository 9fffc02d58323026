"""The load test (issue 8), short: `lgrl-trainer soak` for 30 s with four trainer workers and the
load generator against one planner: no failed decision, every trainer alive until stopped and
exited cleanly, decisions from both sources, planner RSS growth within the bound.

Real processes, no mocks: the soak command starts `lgrl-planner serve` and the `lgrl-trainer
train` workers itself; `make load-test` runs the same command for five minutes.
"""

from __future__ import annotations

import csv
import json
import subprocess
from pathlib import Path

import httpx
from lgrl_shared.schemas import PlanError
from lgrl_trainer.planning.planner_process import console_script
from lgrl_trainer.rl.vec_env import is_no_plan
from lgrl_trainer.tools.soak.loadgen import LoadGenerator, LoadStats
from lgrl_trainer.tools.soak.report import rss_bound_mib
from planner_server import running_planner  # tests/e2e helper

DURATION_S = 30
WORKERS = 4


def test_soak_30s_four_trainers_and_load_generator(tmp_path: Path) -> None:
    out, work = tmp_path / "load.json", tmp_path / "work"
    # 8 envs per trainer: four trainers start faster. The planner's in-memory bounds are small
    # (2,000 entries) and a 4,000-decision prefill fills them, as the five-minute run's 60,000
    # fill the default 20,000: memory must then stay flat however fast the machine is.
    cmd = [console_script("lgrl-trainer"), "soak", "--duration", str(DURATION_S), "--warmup", "5", "--prefill", "4000",
           "--planner-memory-entries", "2000",
           "--workers", str(WORKERS), "--num-envs", "8", "--miss-share", "0.05", "--work-dir", str(work), "--json", str(out)]  # fmt: skip
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=240, check=False)
    assert proc.returncode == 0, f"soak exited with {proc.returncode}:\n{proc.stdout}\n{proc.stderr[-4000:]}"
    r = json.loads(out.read_text())
    lg, tr, pl = r["loadgen"], r["trainers"], r["planner"]

    assert r["duration_s"] >= DURATION_S
    assert r["failed_decisions"] == 0 and lg["failed"] == 0 and tr["failed"] == 0, (lg["failures"], tr["per_worker"])
    assert pl["failed_per_metrics"] == 0 and pl["metrics"]["http_5xx"] == 0
    assert lg["decisions_per_s"] > 0 and tr["decisions_per_s"] > 0
    assert lg["plan_requests"] > 0 and lg["batch_requests"] > 0 and 0 < lg["cached_share"] < 1, "no mix of routes, hits and misses"
    assert len(tr["per_worker"]) == WORKERS
    for w in tr["per_worker"]:
        assert w["alive_until_stop"] and w["exit_code"] == 143 and w["clean_exit"], w  # 143: stopped by SIGTERM
        # The report's figures are the trainer's own log.csv.
        rows = list(csv.DictReader((work / f"trainer-{w['index']}" / "log.csv").open()))
        assert w["decisions_total"] == sum(int(row["planner/requests"]) for row in rows) > 0
        assert (work / f"trainer-{w['index']}" / "checkpoint.pt").exists(), "SIGTERM saves a checkpoint"
    assert pl["rss_start_mib"] > 0 and pl["rss_growth_mib"] <= rss_bound_mib(pl["rss_start_mib"]) == pl["rss_bound_mib"]
    assert r["checks"] == dict.fromkeys(r["checks"], True) and r["passed"]
    assert "load generator" in proc.stdout and "trainers x4" in proc.stdout


def test_load_generator_counts_failures_and_no_plan_apart(tmp_path: Path) -> None:
    """The classifier on the real service's answers: a rule "no plan" item is a legitimate
    answer, an invalid item and a non-200 answer are failed decisions."""
    fixture = json.loads((Path(__file__).parents[1] / "fixtures" / "worlds.json").read_text())["worlds"]
    good = next(w for w in fixture if w["mission"] == "pick up the purple box")
    no_box = {**good, "objects": [o for o in good["objects"] if o["type"] != "box"]}  # the box was destroyed
    items = [{"run_id": "t", "episode_id": "e", "world": w} for w in (good, no_box)] + [{"run_id": "t", "episode_id": "e"}]
    with running_planner(tmp_path) as planner:
        batch = httpx.post(f"{planner.url}/v1/plan/batch", json={"requests": items}, timeout=30)
        single = httpx.post(f"{planner.url}/v1/plan", json=items[1], timeout=30)
    assert batch.status_code == 200
    stats = LoadStats()
    LoadGenerator._check(stats, "/v1/plan/batch", batch.status_code, batch.content, len(items))
    assert (stats.decisions, stats.no_plan, stats.failed) == (1, 1, 1), stats.failures
    assert is_no_plan(PlanError.model_validate(batch.json()["responses"][1]))
    LoadGenerator._check(stats, "/v1/plan", single.status_code, single.content, 1)
    assert stats.no_plan == 2 and stats.failed == 1, (single.status_code, single.text)
    LoadGenerator._check(stats, "/v1/plan", 503, b'{"detail": "busy"}', 1)
    LoadGenerator._check(stats, "/v1/plan", 200, b"not json", 1)
    LoadGenerator._check(stats, "/v1/plan/batch", 200, batch.content, len(items) + 1)  # a result missing
    assert stats.failed == 1 + 1 + 1 + len(items) + 1 and len(stats.failures) == 4
