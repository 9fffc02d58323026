"""RayTasks: the experiment driver's trainings and evaluations as Ray tasks.

Each task is one `lgrl-trainer train` or `eval` command, run by a Ray task in a subprocess (its
output appended to the task's log file); the driver keeps the order rules (an evaluation waits
for its training run), the resume rules (each task decides from its files whether it is done) and
the bookkeeping (`task.finished`, on the driver). Ray places the tasks: each declares its CPU
demand (`task_cpus`, default 1: a training run with `--threads 1`, an evaluation), so a host runs
no more at once than it has CPUs.

Without an address, a local Ray instance with `jobs x task_cpus` CPUs (so at most `jobs` tasks at
a time), a small object store and no dashboard, stopped when the sweep ends. With
`--ray-address ADDRESS` the tasks go to that running cluster; there the paths in the commands
(the interpreter, the runs and results dirs) must be the same on every node: one image or venv
path everywhere and a shared filesystem for runs/ and results/ (docs/deployment.md).

SIGTERM or Ctrl-C cancels the running tasks: each sends its command one SIGTERM (the trainer
checkpoints on it) and waits for it to exit, so a rerun resumes. A command whose Ray worker dies
gets SIGTERM from the kernel (PR_SET_PDEATHSIG) rather than running on unattended.
"""

from __future__ import annotations

import ctypes
import logging
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Sequence
from typing import Any, Protocol

from lgrl_trainer.planning.planner_process import free_port

log = logging.getLogger(__name__)

STOP_GRACE_S = 120.0  # what a trainer gets to write its checkpoint after SIGTERM
CANCEL_REPEAT_S = 5.0  # how often the driver repeats its cancel to a task that still runs
LOCAL_OBJECT_STORE_BYTES = 80 * 1024 * 1024  # tasks pass a few numbers: Ray's minimum is plenty
# Ray gives a local raylet a fixed time to register with its GCS (ray._private.node). On a loaded
# host (a driver under `nice` beside busy cores) that can be missed; a later try may come up.
RAY_RAYLET_WAIT_S = 30
LOCAL_START_TRIES = 3
RAY_START_TIMEOUT = "timed out during startup"  # in the bare Exception ray.init raises then


class RayStartError(RuntimeError):
    """A local Ray instance that did not come up in LOCAL_START_TRIES tries."""


def _init_local(ray: Any, cpus: float) -> None:
    """ray.init of a local instance, tried again when its raylet misses Ray's startup window."""
    for attempt in range(1, LOCAL_START_TRIES + 1):
        try:
            # A free port for the dashboard's head process, which runs even without a dashboard:
            # its fixed default would make two sweeps on one host collide.
            ray.init(address="local", num_cpus=cpus, include_dashboard=False, dashboard_port=free_port(),
                     object_store_memory=LOCAL_OBJECT_STORE_BYTES, log_to_driver=False, configure_logging=False)
            return
        except Exception as exc:  # Ray raises a bare Exception for this one
            if RAY_START_TIMEOUT not in str(exc):
                raise
            ray.shutdown()
            log.warning("the local Ray instance did not start (try %d of %d): %s", attempt, LOCAL_START_TRIES, exc)
    raise RayStartError(
        f"the local Ray instance did not start in {LOCAL_START_TRIES} tries (Ray waits {RAY_RAYLET_WAIT_S} s for its "
        "raylet each time): the host is too busy for Ray's own processes. A driver started under `nice` passes its "
        "priority on to them; start the driver at normal priority and renice its trainings instead")


class Task(Protocol):
    """What the driver's TrainRun and EvalBatch provide."""

    label: str

    @property
    def done(self) -> bool: ...

    @property
    def ready(self) -> bool: ...

    @property
    def log_file(self) -> Any: ...

    def prepare(self) -> None: ...

    def argv(self, planner_url: str) -> list[str]: ...

    def finished(self, returncode: int, wall_s: float) -> None: ...


def _die_with_parent() -> None:
    """In the child, before exec: SIGTERM when the Ray worker that started it dies (Linux)."""
    if sys.platform.startswith("linux"):
        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG


def _wait_interruptibly(proc: subprocess.Popen) -> int:
    """proc.wait() in short slices. Ray's cancel raises KeyboardInterrupt in the task's thread as
    an asynchronous exception, which Python delivers only between bytecodes: a thread blocked in
    one waitpid() for a training of hours would never see it, and the cancel would wait for the
    whole run."""
    while True:
        try:
            return proc.wait(timeout=0.5)
        except subprocess.TimeoutExpired:
            continue


def _let_cancels_in() -> None:
    """Ray's cancel is `_thread.interrupt_main()`, which does nothing while SIGINT is ignored. A
    shell ignores SIGINT for a job it starts with `&` (and nohup keeps it so), Python then leaves it
    ignored, and Ray's processes inherit that: a driver or `ray start` run in the background would
    have workers that no cancel reaches. The task runs in the worker's main thread, where the
    handler can be put back."""
    if signal.getsignal(signal.SIGINT) is signal.SIG_IGN and threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGINT, signal.default_int_handler)


def run_command(argv: list[str], log_file: str, cwd: str) -> tuple[int, float]:
    """Run one command to its end, output appended to log_file: (exit code, wall seconds).

    Ray's cancel raises KeyboardInterrupt here: the command then gets one SIGTERM and
    STOP_GRACE_S to exit (a second signal would stop a trainer without its checkpoint)."""
    import ray

    _let_cancels_in()
    t0 = time.monotonic()
    with open(log_file, "ab") as out:
        out.write(f"# on Ray node {ray.util.get_node_ip_address()}, pid {os.getpid()}\n".encode())
        out.flush()
        proc = subprocess.Popen(argv, stdout=out, stderr=subprocess.STDOUT, cwd=cwd, preexec_fn=_die_with_parent)
    try:
        return _wait_interruptibly(proc), time.monotonic() - t0
    except KeyboardInterrupt:
        proc.send_signal(signal.SIGTERM)
        if _wait_ignoring_interrupts(proc, STOP_GRACE_S) is None:
            proc.kill()
            proc.wait(timeout=10)
        raise


def _wait_ignoring_interrupts(proc: subprocess.Popen, timeout_s: float) -> int | None:
    """The command's exit code within timeout_s, or None. The driver repeats its cancel until the
    task ends (one can be lost while the task starts), so further KeyboardInterrupts land here and
    are let pass: the command has had its one SIGTERM."""
    deadline = time.monotonic() + timeout_s
    while (left := deadline - time.monotonic()) > 0:
        try:
            return proc.wait(timeout=min(0.5, left))
        except (subprocess.TimeoutExpired, KeyboardInterrupt):
            continue
    return proc.poll()


class RayTasks:
    """Runs tasks on Ray, at most `jobs` at a time (None: as many as the cluster's CPUs allow)."""

    def __init__(self, jobs: int | None, *, address: str | None = None, task_cpus: float = 1.0, dry_run: bool = False) -> None:
        if jobs is not None and jobs < 1:
            raise ValueError(f"--jobs must be >= 1, got {jobs}")
        if task_cpus <= 0:
            raise ValueError(f"--task-cpus must be > 0, got {task_cpus:g}")
        self.jobs = jobs
        self.address = address
        self.task_cpus = task_cpus
        self.dry_run = dry_run
        self._connected = False

    def __enter__(self) -> RayTasks:
        return self

    def __exit__(self, *exc: object) -> None:
        self.shutdown()

    def shutdown(self) -> None:
        """Disconnect from Ray if this runner connected (a local instance stops with it). A process
        that stays a driver of a cluster that is then stopped is exited by Ray itself, with no
        traceback: callers that go on afterwards (a test process) must disconnect first."""
        if self._connected:
            import ray

            ray.shutdown()
            self._connected = False

    def _connect(self) -> Any:
        if not self.address:
            os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")  # see below
        import ray

        if ray.is_initialized():
            return ray
        self._connected = True
        if self.address:
            log.info("Ray cluster at %s", self.address)
            ray.init(address=self.address, log_to_driver=False, configure_logging=False)
        else:
            # A local instance talks to itself only, so on loopback: Ray's mode for a host that
            # is never part of a cluster (set above, before ray is first imported), rather than on
            # the host's network address.
            cpus = (self.jobs or 2) * self.task_cpus
            log.info("local Ray instance with %g CPUs", cpus)
            _init_local(ray, cpus)
        return ray

    def run(self, tasks: Sequence[Task], planner_url: str) -> list[str]:
        """Run the tasks not yet done, in order, each once what it waits for is done; the labels
        of those that failed or could not run."""
        queue = [t for t in tasks if not t.done]
        for t in tasks:
            if t.done:
                log.info("%s: done, skipped", t.label)
        if self.dry_run:
            for t in queue:
                print(" ".join(t.argv(planner_url)))
            return []
        if not queue:
            return []
        ray = self._connect()
        remote = ray.remote(run_command).options(num_cpus=self.task_cpus, max_retries=0)
        failed: list[str] = []
        running: dict[Any, tuple[Task, float]] = {}
        previous = signal.signal(signal.SIGTERM, _raise_interrupt)
        try:
            while queue or running:
                while (self.jobs is None or len(running) < self.jobs) and (task := next((t for t in queue if t.ready), None)):
                    queue.remove(task)
                    running[self._submit(remote, task, planner_url)] = (task, time.monotonic())
                if queue and not running:  # what they wait for has ended without finishing
                    for task in queue:
                        log.error("%s: not run, since %s did not finish", task.label, getattr(getattr(task, "after", None), "label", "?"))
                    failed += [t.label for t in queue]
                    break
                ready, _ = ray.wait(list(running), num_returns=1, timeout=1.0)
                for ref in ready:
                    task, t0 = running.pop(ref)
                    try:
                        returncode, wall_s = ray.get(ref)
                    except Exception as exc:  # the task itself failed (its worker died, say)
                        log.error("%s: Ray task failed: %s", task.label, exc)
                        returncode, wall_s = -1, time.monotonic() - t0
                    task.finished(returncode, wall_s)
                    if returncode != 0:
                        log.error("%s exited with %d; see %s", task.label, returncode, task.log_file)
                        failed.append(task.label)
                    else:
                        log.info("%s finished in %.0f s", task.label, wall_s)
        except KeyboardInterrupt:
            log.warning("interrupted: stopping %d running task(s); rerun the same command to resume", len(running))
            self._cancel(ray, list(running))
            for ref, (task, t0) in running.items():
                task.finished(130, time.monotonic() - t0)
            raise
        finally:
            # Ray stays up for the driver's next batch of tasks (robustness runs one per error
            # rate); ray.init's own exit hook stops a local instance when the driver exits.
            signal.signal(signal.SIGTERM, previous)
        return failed

    def _cancel(self, ray: Any, refs: list[Any]) -> None:
        """Ray's cancel, which run_command turns into one SIGTERM to its command (a trainer then
        checkpoints), and a wait for the commands' exit. The cancel is sent again every
        CANCEL_REPEAT_S to the tasks still running, in case one arrives before the task's
        run_command has made itself cancellable (_let_cancels_in); run_command ignores the
        repeats."""
        deadline = time.monotonic() + STOP_GRACE_S + 15
        pending = list(refs)
        while pending and (left := deadline - time.monotonic()) > 0:
            for ref in pending:
                ray.cancel(ref)
            _, pending = ray.wait(pending, num_returns=len(pending), timeout=min(CANCEL_REPEAT_S, left))

    def _submit(self, remote: Any, task: Task, planner_url: str) -> Any:
        task.prepare()
        argv = task.argv(planner_url)
        log_file = task.log_file
        log_file.parent.mkdir(parents=True, exist_ok=True)
        log.info("%s: %s", task.label, " ".join(argv[2:]))
        with open(log_file, "ab") as out:
            out.write(f"\n$ {' '.join(argv)}\n".encode())
        return remote.remote(argv, str(os.path.abspath(log_file)), os.getcwd())


def _raise_interrupt(signum: int, frame: object) -> None:
    raise KeyboardInterrupt
