"""`lgrl-trainer soak`: the load test. One planner, N trainer workers and a load generator, for
--duration seconds; it reports failed decisions, decisions/s, latency and the planner's memory.

    lgrl-trainer soak --duration 300 --workers 4 --clients 16 --json results/reliability/load.json

Timeline: `lgrl-planner serve` starts (rule backend, a data dir of its own) and N `lgrl-trainer
train` subprocesses start against it. Meanwhile --prefill decisions with distinct keys fill the
planner's bounded caches. Once every trainer has logged an update, the load generator (this
process, lgrl_planner.loadgen's keep-alive client on --clients connections) starts sending
/v1/plan and /v1/plan/batch requests built from real WorldStates of real envs; after --warmup
seconds of it the planner's VmRSS is the start figure and the measured window begins. At its
end the RSS is read again, the load generator stops, the trainers get SIGTERM and are waited
for, and the planner's /metrics are read.

A failed decision is a transport error, a timeout, a non-200 answer or one that does not parse
(load generator), an error item of a batch, or a retried outage (trainers). A PlanError whose
reason is that the rule planner has no plan for the world (the agent destroyed the box) is a
legitimate answer and is counted apart (`no_plan`). The exit status is 1 when any decision
failed, any trainer exited abnormally, either source made no decisions, or the RSS grew past
the bound (see rss_bound_mib).

The code: `loadgen` (the load generator and the worlds it sends), `workers` (the trainer
subprocesses), `report` (the planner's memory and /metrics, the report table) and `command` (the
subcommand: one Soak run from start to report).
"""
