"""HttpPlanner, the trainer's client, against a real planner: batches, chunks, outages."""

from __future__ import annotations

import logging
import socket
import threading
import time

import httpx
import pytest

from lgrl_shared.schemas import PlanError, PlanRequest, PlanResponse

from lgrl_trainer.planning.planner_client import HttpPlanner, PlannerRequestError, PlannerUnavailable, parse_planner_urls


def requests_for(worlds, body, n: int, *, run_id: str = "run-c") -> list[PlanRequest]:
    return [PlanRequest.model_validate(body(worlds[i % len(worlds)], run_id=run_id, episode_id=f"ep-{i}")) for i in range(n)]


def test_plan_batch_in_order_and_chunked(planner, worlds, body) -> None:
    reqs = requests_for(worlds, body, 7)
    with HttpPlanner(planner.url, max_batch=3, run_id="run-chunks") as client:
        results = client.plan_batch(reqs)
        assert client.health()["status"] == "ready"
    assert len(results) == 7 and all(isinstance(r, PlanResponse) for r in results)
    with HttpPlanner(planner.url) as client:
        again = client.plan_batch(reqs)
    assert [r.subgoal for r in results] == [r.subgoal for r in again]
    assert all(r.cached for r in again)
    runs = {r["run_id"]: r for r in httpx.get(planner.url + "/v1/runs").json()}
    assert runs["run-chunks"]["decisions"] == 7  # run_id stamped on every request


def test_a_refused_item_is_a_plan_error(planner, worlds, body) -> None:
    req = PlanRequest.model_validate(body(worlds[0]))
    with HttpPlanner(planner.url, backend="no-such-backend") as client:
        (result,) = client.plan_batch([req])
    assert isinstance(result, PlanError) and result.status == 422 and "no-such-backend" in result.detail


def test_413_splits_the_chunk(start_planner, worlds, body) -> None:
    server = start_planner(env={"LGRL_PLANNER_MAX_BODY_BYTES": "8192"})
    reqs = requests_for(worlds, body, 12)
    with HttpPlanner(server.url) as client:
        results = client.plan_batch(reqs)
    assert all(isinstance(r, PlanResponse) for r in results)


def test_wrong_token_raises_at_once(start_planner, worlds, body) -> None:
    server = start_planner(env={"LGRL_PLANNER_AUTH_TOKENS": "right"})
    reqs = requests_for(worlds, body, 1)
    with HttpPlanner(server.url, token="wrong", outage_deadline_s=30) as client:
        t0 = time.monotonic()
        with pytest.raises(PlannerRequestError, match="401"):
            client.plan_batch(reqs)
        assert time.monotonic() - t0 < 5
    with HttpPlanner(server.url, token="right") as client:
        assert isinstance(client.plan_batch(reqs)[0], PlanResponse)


def test_retries_across_a_planner_restart(start_planner, worlds, body, caplog) -> None:
    server = start_planner()
    reqs = requests_for(worlds, body, 3)
    client = HttpPlanner(server.url, outage_deadline_s=60, backoff_base_s=0.1, backoff_max_s=0.5, seed=0)
    assert all(isinstance(r, PlanResponse) for r in client.plan_batch(reqs))
    server.stop()
    restarter = threading.Timer(1.0, server.start)
    restarter.start()
    with caplog.at_level(logging.WARNING, logger="lgrl_trainer.planning.planner_client"):
        results = client.plan_batch(reqs)
    restarter.join()
    client.close()
    assert all(isinstance(r, PlanResponse) and r.cached for r in results)  # same data dir: hits
    assert any(f"planner at {server.url} unreachable" in m and "deadline in" in m for m in caplog.messages)


def test_gives_up_after_the_outage_deadline(worlds, body) -> None:
    with socket.socket() as s:  # a port nothing listens on
        s.bind(("127.0.0.1", 0))
        url = f"http://127.0.0.1:{s.getsockname()[1]}"
    with HttpPlanner(url, outage_deadline_s=0.5, backoff_base_s=0.05, seed=1) as client:
        t0 = time.monotonic()
        with pytest.raises(PlannerUnavailable, match="lgrl-planner serve"):
            client.plan_batch(requests_for(worlds, body, 1))
        assert 0.5 <= time.monotonic() - t0 < 5
        assert client.health()["status"] == "unreachable"


# --- several replicas: spread and failover ---------------------------------------------------


def _decisions(url: str, run_id: str) -> int:
    return sum(r["decisions"] for r in httpx.get(url + "/v1/runs").json() if r["run_id"] == run_id)


def test_requests_spread_over_replicas_and_fail_over_when_one_dies(start_planner, worlds, body, caplog) -> None:
    a, b = start_planner(name="a"), start_planner(name="b")
    with HttpPlanner(f"{a.url}, {b.url}/", run_id="run-spread", backoff_base_s=0.1, seed=1) as client:
        assert client.urls == [a.url, b.url]
        for i in range(4):
            assert all(isinstance(r, PlanResponse) for r in client.plan_batch(requests_for(worlds, body, 2, run_id=f"x{i}")))
        assert (_decisions(a.url, "run-spread"), _decisions(b.url, "run-spread")) == (4, 4)  # in turn
        a.stop()
        t0 = time.monotonic()
        with caplog.at_level(logging.WARNING, logger="lgrl_trainer.planning.planner_client"):
            results = [client.plan_batch(requests_for(worlds, body, 2, run_id=f"y{i}")) for i in range(4)]
        assert time.monotonic() - t0 < 5  # no outage wait while a replica answers
        assert all(isinstance(r, PlanResponse) for batch in results for r in batch)
        assert _decisions(b.url, "run-spread") == 4 + 8
        assert any(f"planner at {a.url} unreachable" in m and "next replica" in m for m in caplog.messages)
        a.start()
        for i in range(6):  # back in turn once its rest is over
            client.plan_batch(requests_for(worlds, body, 1, run_id=f"z{i}"))
            time.sleep(0.1)
        assert _decisions(a.url, "run-spread") > 0


def test_every_replica_down_is_the_same_outage_rule(worlds, body) -> None:
    ports = []
    for _ in range(2):
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            ports.append(s.getsockname()[1])
    urls = ",".join(f"http://127.0.0.1:{p}" for p in ports)
    with HttpPlanner(urls, outage_deadline_s=1.0, backoff_base_s=0.1, backoff_max_s=0.2) as client:
        t0 = time.monotonic()
        with pytest.raises(PlannerUnavailable, match="unreachable for") as info:
            client.plan_batch(requests_for(worlds, body, 1))
        assert time.monotonic() - t0 < 5 and all(str(p) in str(info.value) for p in ports)
        assert client.health()["status"] == "unreachable"


@pytest.mark.parametrize("bad", ["", "127.0.0.1:8000", "http://a:1,,http://b:2", "ftp://x"])
def test_a_malformed_url_list_is_refused(bad: str) -> None:
    with pytest.raises(ValueError, match="comma-separated"):
        parse_planner_urls(bad)
