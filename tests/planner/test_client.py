"""HttpPlanner, the trainer's client, against a real planner: batches, chunks, outages."""

from __future__ import annotations

import logging
import socket
import threading
import time

import httpx
import pytest

from lgrl_shared.schemas import PlanError, PlanRequest, PlanResponse

from lgrl_trainer.planning.planner_client import (
    HttpPlanner,
    PlannerRequestError,
    PlannerUnavailable,
    parse_planner_urls,
    rule_settings_differ,
)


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


class _DropFirstRequest:
    """A TCP proxy to `target` that reads the first connection's request and closes it without an
    answer (a server closing a kept-alive connection as the request arrives); later connections
    are piped through."""

    def __init__(self, target_port: int) -> None:
        self.target_port = target_port
        self.connections = 0
        self._sock = socket.create_server(("127.0.0.1", 0))
        self.url = f"http://127.0.0.1:{self._sock.getsockname()[1]}"
        threading.Thread(target=self._accept, daemon=True).start()

    def _accept(self) -> None:
        while True:
            try:
                conn, _ = self._sock.accept()
            except OSError:
                return
            self.connections += 1
            if self.connections == 1:
                conn.recv(65536)
                conn.close()
                continue
            upstream = socket.create_connection(("127.0.0.1", self.target_port))
            for a, b in ((conn, upstream), (upstream, conn)):
                threading.Thread(target=self._pipe, args=(a, b), daemon=True).start()

    @staticmethod
    def _pipe(src: socket.socket, dst: socket.socket) -> None:
        try:
            while data := src.recv(65536):
                dst.sendall(data)
        except OSError:
            pass
        finally:
            for s in (src, dst):
                try:
                    s.shutdown(socket.SHUT_RDWR)
                except OSError:
                    pass

    def close(self) -> None:
        self._sock.close()


def test_a_connection_closed_under_a_request_is_sent_again_at_once(planner, worlds, body, caplog) -> None:
    proxy = _DropFirstRequest(int(planner.url.rsplit(":", 1)[1]))
    caplog.set_level(logging.WARNING, logger="lgrl_trainer.planning.planner_client")
    try:
        # With a 5 s backoff, counting it as an outage would sleep at least 2.5 s and log it.
        with HttpPlanner(proxy.url, backoff_base_s=5.0, run_id="run-keepalive") as client:
            t0 = time.monotonic()
            (result,) = client.plan_batch(requests_for(worlds, body, 1, run_id="run-keepalive"))
            elapsed = time.monotonic() - t0
    finally:
        proxy.close()
    assert isinstance(result, PlanResponse)
    assert proxy.connections == 2 and elapsed < 2.0
    assert not [m for m in caplog.messages if "unreachable" in m]
    assert _decisions(planner.url, "run-keepalive") == 1  # the dropped request never reached it


def test_the_server_keeps_an_idle_connection_past_uvicorns_five_seconds(planner) -> None:
    """One keep-alive connection, two requests 6 s apart: the server must not have closed it
    (KEEP_ALIVE_S), or a client could send into a connection being closed."""
    host, port = planner.url.removeprefix("http://").split(":")
    request = f"GET /healthz HTTP/1.1\r\nHost: {host}\r\n\r\n".encode()
    with socket.create_connection((host, int(port)), timeout=5) as conn:
        for pause in (0.0, 6.0):
            time.sleep(pause)
            conn.sendall(request)
            assert _read_response(conn).startswith(b"HTTP/1.1 200")


def _read_response(conn: socket.socket) -> bytes:
    """One whole HTTP/1.1 response (headers, then Content-Length bytes of body)."""
    data = b""
    while b"\r\n\r\n" not in data:
        chunk = conn.recv(65536)
        assert chunk, "the server closed the connection"
        data += chunk
    head, _, rest = data.partition(b"\r\n\r\n")
    length = next(int(line.split(b":")[1]) for line in head.split(b"\r\n") if line.lower().startswith(b"content-length:"))
    while len(rest) < length:
        chunk = conn.recv(65536)
        assert chunk, "the server closed the connection"
        rest += chunk
    return head


@pytest.mark.parametrize("health, expected", [
    ({"status": "ready", "rules": {"door_subgoals": "all", "approach_subgoals": True}}, None),
    ({"status": "ready", "rules": {"door_subgoals": "goal", "approach_subgoals": True}},
     "the service plans with LGRL_PLANNER_RULE_DOOR_SUBGOALS=goal LGRL_PLANNER_RULE_APPROACH_SUBGOALS=true; "
     "these subgoals need LGRL_PLANNER_RULE_DOOR_SUBGOALS=all LGRL_PLANNER_RULE_APPROACH_SUBGOALS=true"),
    ({"status": "ready"}, "the service does not say which rule settings it plans with; these subgoals need "
     "LGRL_PLANNER_RULE_DOOR_SUBGOALS=all LGRL_PLANNER_RULE_APPROACH_SUBGOALS=true"),
])
def test_rule_settings_differ_names_what_the_service_needs(health: dict, expected: str | None) -> None:
    assert rule_settings_differ(health, "all", True) == expected
