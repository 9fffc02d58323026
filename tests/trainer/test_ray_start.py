"""A local Ray instance whose raylet misses Ray's startup window (30 s, fixed in Ray) is started
again, and given up on with an error that says what to do; other failures are not retried."""

from __future__ import annotations

from typing import Any

import pytest

from lgrl_trainer.tools import ray_tasks

# The message of the bare Exception ray.init raises when the raylet does not register in time.
LATE_RAYLET = ("The current node timed out during startup. This could happen because some of the raylet "
               "failed to startup or the GCS has become overloaded.")


class _LateRay:
    """The two calls _init_local makes of the ray module; init fails `failures` times first."""

    def __init__(self, failures: int, message: str = LATE_RAYLET) -> None:
        self.failures, self.message = failures, message
        self.inits = self.shutdowns = 0
        self.kwargs: dict[str, Any] = {}

    def init(self, **kwargs: Any) -> None:
        self.inits += 1
        if self.inits <= self.failures:
            raise Exception(self.message)
        self.kwargs = kwargs

    def shutdown(self) -> None:
        self.shutdowns += 1


def test_a_late_raylet_is_started_again(caplog: pytest.LogCaptureFixture) -> None:
    ray = _LateRay(failures=1)
    ray_tasks._init_local(ray, 2)
    assert (ray.inits, ray.shutdowns) == (2, 1)
    assert (ray.kwargs["address"], ray.kwargs["num_cpus"], ray.kwargs["include_dashboard"]) == ("local", 2, False)
    assert f"try 1 of {ray_tasks.LOCAL_START_TRIES}" in caplog.text


def test_a_raylet_late_every_time_is_an_error_that_says_what_to_do() -> None:
    ray = _LateRay(failures=ray_tasks.LOCAL_START_TRIES)
    with pytest.raises(ray_tasks.RayStartError, match=r"did not start in 3 tries .* renice its trainings"):
        ray_tasks._init_local(ray, 2)
    assert ray.inits == ray.shutdowns == ray_tasks.LOCAL_START_TRIES


def test_any_other_failure_is_raised_at_once() -> None:
    ray = _LateRay(failures=1, message="object store memory too small")
    with pytest.raises(Exception, match="object store memory too small"):
        ray_tasks._init_local(ray, 2)
    assert (ray.inits, ray.shutdowns) == (1, 0)
