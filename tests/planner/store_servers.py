"""A real redis-server and a real PostgreSQL for the tests, each on a free loopback port with its
data in a temp dir, started and stopped by the test that owns it (Debian's packages, installed
by `make stores`; without them the tests that need them skip with the reason).

PostgreSQL refuses to run as root: as root, the cluster is initialised and run as the `postgres`
user the Debian package creates (runuser), in a directory that user owns. Both servers require a
password, so the tests can check that it never shows in a log, a trace or /readyz.
"""

from __future__ import annotations

import glob
import os
import shutil
import signal
import socket
import subprocess
import tempfile
import time
from pathlib import Path

import pytest

REDIS_PASSWORD = "redis-pw-3f9c1e"
PG_PASSWORD = "pg-pw-8b2d47"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait_port(port: int, timeout_s: float, proc: subprocess.Popen | None, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if proc is not None and proc.poll() is not None:
            raise RuntimeError(f"{what} exited with {proc.returncode}")
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.05)
    raise RuntimeError(f"{what} did not listen on 127.0.0.1:{port} within {timeout_s}s")


class RedisServer:
    """redis-server on 127.0.0.1 with a password and no persistence; stop/start keep the port."""

    def __init__(self, workdir: Path) -> None:
        self.binary = shutil.which("redis-server")
        if self.binary is None:
            pytest.skip("redis-server is not installed (make stores installs it)")
        self.workdir = workdir
        workdir.mkdir(parents=True, exist_ok=True)
        self.port = free_port()
        self.url = f"redis://:{REDIS_PASSWORD}@127.0.0.1:{self.port}/0"
        self.proc: subprocess.Popen | None = None

    def start(self) -> RedisServer:
        cmd = [self.binary, "--port", str(self.port), "--bind", "127.0.0.1", "--requirepass", REDIS_PASSWORD,
               "--save", "", "--appendonly", "no", "--dir", str(self.workdir), "--maxmemory", "64mb"]  # fmt: skip
        log = (self.workdir / "redis.log").open("ab")
        self.proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT)
        log.close()
        _wait_port(self.port, 15, self.proc, "redis-server")
        return self

    def stop(self) -> None:
        if self.proc is not None:
            self.resume()
            self.proc.terminate()
            try:
                self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
            self.proc = None

    def pause(self) -> None:
        """Freeze the server (SIGSTOP): connections stay open and nothing answers, a slow store."""
        assert self.proc is not None
        self.proc.send_signal(signal.SIGSTOP)

    def resume(self) -> None:
        if self.proc is not None:
            self.proc.send_signal(signal.SIGCONT)


def _pg_bin(name: str) -> str | None:
    found = sorted(glob.glob(f"/usr/lib/postgresql/*/bin/{name}"))
    return found[-1] if found else shutil.which(name)


class PostgresServer:
    """A throwaway PostgreSQL cluster on 127.0.0.1 with role and database `lgrl` (password auth
    over TCP); stop/start keep the port and the data."""

    def __init__(self) -> None:
        self.initdb, self.pg_ctl = _pg_bin("initdb"), _pg_bin("pg_ctl")
        if self.initdb is None or self.pg_ctl is None:
            pytest.skip("PostgreSQL is not installed (make stores installs it)")
        self.as_root = os.geteuid() == 0
        # Short path: the server's Unix socket lives here too, and socket paths are capped at 107 bytes.
        self.dir = Path(tempfile.mkdtemp(prefix="lgrl-pg-"))
        if self.as_root:
            shutil.chown(self.dir, "postgres", "postgres")
        self.data = self.dir / "data"
        self.port = free_port()
        self.url = f"postgresql://lgrl:{PG_PASSWORD}@127.0.0.1:{self.port}/lgrl"
        self._initialised = False

    def _run(self, *cmd: str, check: bool = True) -> subprocess.CompletedProcess:
        argv = ["runuser", "-u", "postgres", "--", *cmd] if self.as_root else list(cmd)
        return subprocess.run(argv, capture_output=True, text=True, check=check, timeout=120, cwd=self.dir)

    def start(self) -> PostgresServer:
        if not self._initialised:
            self._run(self.initdb, "-D", str(self.data), "-U", "postgres", "--auth-local=trust",
                      "--auth-host=scram-sha-256", "--no-sync", "-E", "UTF8")  # fmt: skip
        opts = (f"-p {self.port} -k {self.dir} -c listen_addresses=127.0.0.1 -c fsync=off -c synchronous_commit=off "
                "-c full_page_writes=off -c shared_buffers=16MB -c max_connections=40")  # fmt: skip
        self._run(self.pg_ctl, "-D", str(self.data), "-o", opts, "-l", str(self.dir / "pg.log"), "-w", "-t", "60", "start")
        if not self._initialised:
            self.admin(f"CREATE ROLE lgrl LOGIN PASSWORD '{PG_PASSWORD}'", "CREATE DATABASE lgrl OWNER lgrl")
            self._initialised = True
        return self

    def admin(self, *statements: str, db: str = "postgres") -> None:
        """Run statements as the superuser over the Unix socket (trust)."""
        import psycopg

        with psycopg.connect(host=str(self.dir), port=self.port, user="postgres", dbname=db, autocommit=True) as conn:
            for sql in statements:
                conn.execute(sql)

    def connect(self):  # -> psycopg.Connection, as the planner's role
        import psycopg

        return psycopg.connect(self.url, autocommit=True)

    def stop(self) -> None:
        self._run(self.pg_ctl, "-D", str(self.data), "-m", "fast", "-w", "stop", check=False)

    def destroy(self) -> None:
        self.stop()
        shutil.rmtree(self.dir, ignore_errors=True)
