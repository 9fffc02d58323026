"""The deployment files: docker-compose.yml, the two Dockerfiles and .env.example.

No machine here can pull base images or run a docker engine, so the images are not built.
What is checked instead: `docker compose config` where a compose plugin answers; everywhere,
the compose file as YAML (services, healthcheck, volumes, env file, scaling); and that the
commands the images run are the real CLI commands: the planner's is started here and its
healthcheck command run against it, the trainer's is parsed by the trainer's own parser.
"""

from __future__ import annotations

import importlib.util
import json
import os
import re
import shlex
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

yaml = pytest.importorskip("yaml", reason="PyYAML is in requirements-dev.txt: run `make install`")

from planner_server import running_planner  # noqa: E402  (tests/e2e helper)

ROOT = Path(__file__).resolve().parents[2]
COMPOSE = ROOT / "docker-compose.yml"
ENV_EXAMPLE = ROOT / ".env.example"
PLANNER_DOCKERFILE = ROOT / "services/planner/Dockerfile"
TRAINER_DOCKERFILE = ROOT / "services/trainer/Dockerfile"
LLM_DOCKERFILE = ROOT / "services/llm/Dockerfile"

_VAR_RE = re.compile(r"\$\{(?P<name>[A-Za-z_][A-Za-z0-9_]*)(?::-(?P<default>[^}]*))?\}")


def interpolate(text: str, env: dict[str, str] | None = None) -> str:
    """Compose's interpolation of the forms this file uses: ${VAR}, ${VAR:-default}, $$."""
    env = env or {}
    out = _VAR_RE.sub(lambda m: env.get(m["name"]) or (m["default"] or ""), text.replace("$$", "\0"))
    assert "$" not in out.replace("\0", ""), f"compose syntax this test does not know in {text!r}"
    return out.replace("\0", "$")


@pytest.fixture(scope="module")
def compose() -> dict:
    return yaml.safe_load(COMPOSE.read_text())


def env_example() -> tuple[dict[str, str], set[str]]:
    """(the settings .env.example sets, every name it documents, commented-out keys included)."""
    active, documented = {}, set()
    for line in ENV_EXAMPLE.read_text().splitlines():
        m = re.match(r"^(?P<comment>#\s*)?(?P<name>[A-Z][A-Z0-9_]*)=(?P<value>.*)$", line.strip())
        if m:
            documented.add(m["name"])
            if not m["comment"]:
                active[m["name"]] = m["value"].strip()
    return active, documented


def dockerfile_instruction(path: Path, name: str) -> list[str]:
    """Values of every `name` instruction, continuation lines joined."""
    text = re.sub(r"\\\n\s*", " ", path.read_text())
    return [line.split(None, 1)[1] for line in text.splitlines() if line.split(None, 1)[:1] == [name]]


def trainer_shell_command(service: dict) -> str:
    command = service["command"]
    assert command[:2] == ["sh", "-c"], "the trainer runs through a shell, so $HOSTNAME names each replica's run dir"
    return command[2]


# --- docker compose itself, where it exists -------------------------------------------------


def _compose_plugin() -> bool:
    docker = shutil.which("docker")
    if docker is None:
        return False
    return subprocess.run([docker, "compose", "version"], capture_output=True).returncode == 0


@pytest.mark.skipif(not _compose_plugin(), reason="no `docker compose` plugin on this machine; the YAML checks below cover the file")
def test_docker_compose_config_accepts_the_file(tmp_path: Path) -> None:
    result = subprocess.run(
        ["docker", "compose", "-f", str(COMPOSE), "config", "--format", "json"],
        capture_output=True, text=True, cwd=ROOT,
    )
    assert result.returncode == 0, result.stderr
    config = json.loads(result.stdout)
    assert set(config["services"]) == {"planner", "trainer"}
    command = " ".join(config["services"]["trainer"]["command"])
    assert re.search(r"--run-dir /runs/\$+\{?HOSTNAME", command), command  # $ left for the container's shell


# --- the compose file as YAML ---------------------------------------------------------------


def _default_services(compose: dict) -> dict:
    """The services `docker compose up` starts: those without a profile."""
    return {name: svc for name, svc in compose["services"].items() if not svc.get("profiles")}


def test_services_images_and_ports(compose: dict) -> None:
    services = _default_services(compose)
    assert set(services) == {"planner", "trainer"}
    assert services["planner"]["build"] == {"context": ".", "dockerfile": "services/planner/Dockerfile"}
    assert services["trainer"]["build"] == {"context": ".", "dockerfile": "services/trainer/Dockerfile"}
    assert interpolate(services["planner"]["ports"][0]) == "8000:8000"


def test_trainer_can_scale(compose: dict) -> None:
    # `--scale trainer=3` fails on a fixed container name or a published host port.
    trainer = compose["services"]["trainer"]
    assert "container_name" not in trainer
    assert "ports" not in trainer
    assert trainer["depends_on"] == {"planner": {"condition": "service_healthy"}}
    assert "--run-dir /runs/$${HOSTNAME}" in trainer_shell_command(trainer)


def test_replicas_profile_shares_redis_and_postgres(compose: dict) -> None:
    services = compose["services"]
    replicas = {name for name, svc in services.items() if svc.get("profiles") == ["replicas"]}
    assert replicas == {"redis", "postgres", "planner-a", "planner-b", "trainer-replicas"}
    for name in ("planner-a", "planner-b"):
        env = services[name]["environment"]
        assert env["LGRL_PLANNER_CACHE_URL"] == "redis://redis:6379/0"
        assert interpolate(env["LGRL_PLANNER_TRACE_URL"]) == "postgresql://lgrl:lgrl-change-me@postgres:5432/lgrl"
        assert services[name]["command"] == services["planner"]["command"]
        assert set(services[name]["depends_on"]) == {"redis", "postgres"}
    assert {interpolate(services[n]["ports"][0]) for n in ("planner-a", "planner-b")} == {"8001:8000", "8002:8000"}
    script = interpolate(trainer_shell_command(services["trainer-replicas"]))
    assert "--planner-url http://planner-a:8000,http://planner-b:8000" in script


def test_named_volumes_hold_data_and_runs(compose: dict) -> None:
    assert set(compose["volumes"]) == {"planner-data", "trainer-runs", "postgres-data"}
    assert compose["services"]["planner"]["volumes"] == ["planner-data:/data"]
    assert compose["services"]["trainer"]["volumes"] == ["trainer-runs:/runs"]
    planner_cmd = compose["services"]["planner"]["command"]
    assert planner_cmd[planner_cmd.index("--data-dir") + 1] == "/data"


def test_healthcheck_is_readyz_without_curl(compose: dict) -> None:
    check = compose["services"]["planner"]["healthcheck"]
    assert check["test"][:3] == ["CMD", "python", "-c"]
    assert "http://127.0.0.1:8000/readyz" in check["test"][3]
    # the Dockerfile carries the same check, so the image is healthy-checked outside compose too
    (dockerfile_check,) = dockerfile_instruction(PLANNER_DOCKERFILE, "HEALTHCHECK")
    assert json.loads(dockerfile_check.split("CMD", 1)[1]) == check["test"][1:]


def test_keys_come_from_an_uncommitted_env_file(compose: dict) -> None:
    assert compose["services"]["planner"]["env_file"] == [{"path": ".env", "required": False}]
    assert ".env" in (ROOT / ".gitignore").read_text().split()
    active, documented = env_example()
    used = {name for name, _ in _VAR_RE.findall(COMPOSE.read_text().replace("$$", ""))}
    missing = used - documented
    assert not missing, f"variables used in docker-compose.yml but not in .env.example: {sorted(missing)}"
    for key in ("DEEPSEEK_API_KEY", "OPENAI_API_KEY", "LGRL_PLANNER_API_KEY"):
        # documented, but commented out: an empty KEY= would reach the planner as a set, empty key
        assert key in documented and key not in active, f"{key}: document it commented out in .env.example"


def test_env_example_is_a_valid_planner_config(monkeypatch: pytest.MonkeyPatch) -> None:
    from lgrl_planner.settings import ENV_PREFIX, Settings

    active, documented = env_example()
    fields = set(Settings.model_fields)
    for name in documented:
        if name.startswith(ENV_PREFIX) and name not in ("LGRL_PLANNER_PORT", "LGRL_PLANNER_API_KEY"):
            # LGRL_PLANNER_PORT is compose's host port; the API key has its own alias
            assert name.removeprefix(ENV_PREFIX).lower() in fields, f"{name} in .env.example is no planner setting"
    for name in list(os.environ):
        if name.startswith(ENV_PREFIX) or name.endswith("_API_KEY"):
            monkeypatch.delenv(name)
    for name, value in active.items():
        monkeypatch.setenv(name, value)
    settings = Settings()
    assert settings.backend == "rule"
    assert settings.auth_tokens == []  # the example runs without auth until a token is set
    assert settings.deepseek_api_key is None and settings.openai_api_key is None


# --- the images run the CLI commands the tests run ------------------------------------------


def test_dockerfiles_base_and_torch_builds() -> None:
    assert dockerfile_instruction(PLANNER_DOCKERFILE, "FROM") == ["python:3.11-slim"]
    assert dockerfile_instruction(TRAINER_DOCKERFILE, "FROM") == ["python:3.11-slim"]
    planner_runs = " ".join(dockerfile_instruction(PLANNER_DOCKERFILE, "RUN"))
    trainer_runs = dockerfile_instruction(TRAINER_DOCKERFILE, "RUN")
    assert "torch" not in planner_runs
    assert "pip install ./shared ./services/planner" in planner_runs
    assert trainer_runs[0] == "pip install torch==2.13.0 --index-url https://download.pytorch.org/whl/cpu"
    assert "pip install ./shared ./services/planner ./services/trainer" in trainer_runs


def test_planner_image_command_is_the_compose_command(compose: dict) -> None:
    (cmd,) = dockerfile_instruction(PLANNER_DOCKERFILE, "CMD")
    assert json.loads(cmd) == compose["services"]["planner"]["command"]


def _with(argv: list[str], flag: str, value: str) -> list[str]:
    out = list(argv)
    out[out.index(flag) + 1] = value
    return out


@pytest.mark.skipif(importlib.util.find_spec("lgrl_planner.cli") is None, reason="lgrl_planner.cli not built yet")
def test_planner_command_serves_and_passes_its_healthcheck(compose: dict, tmp_path: Path) -> None:
    # The compose command itself, with only the address and the data dir moved for a test.
    argv = compose["services"]["planner"]["command"]
    argv = _with(_with(_with(argv, "--host", "127.0.0.1"), "--port", "{port}"), "--data-dir", "{data_dir}")
    with running_planner(tmp_path, argv) as planner:
        check = compose["services"]["planner"]["healthcheck"]["test"]
        code = check[3].replace("127.0.0.1:8000", f"127.0.0.1:{planner.port}")
        result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=30)
        assert result.returncode == 0, result.stderr
        assert (planner.data_dir / "traces.sqlite3").exists()
    # and the same check fails once nothing answers
    assert subprocess.run([sys.executable, "-c", code], capture_output=True, timeout=30).returncode != 0


def test_llm_service_runs_llm_serve_behind_a_profile(compose: dict) -> None:
    from lgrl_planner.cli import build_parser

    llm = compose["services"]["llm"]
    assert llm["profiles"] == ["llm"]  # `docker compose up` alone does not build llama.cpp
    assert llm["build"] == {"context": ".", "dockerfile": "services/llm/Dockerfile"}
    (cmd,) = dockerfile_instruction(LLM_DOCKERFILE, "CMD")
    assert json.loads(cmd) == llm["command"]
    args = build_parser().parse_args(llm["command"][1:])
    assert (args.command, args.host, args.port) == ("llm-serve", "0.0.0.0", 8081)
    assert "http://127.0.0.1:8081/v1/models" in llm["healthcheck"]["test"][3]
    planner_env = compose["services"]["planner"]["environment"]
    assert interpolate(planner_env["LGRL_PLANNER_LOCAL_BASE_URL"]) == "http://llm:8081/v1"


def test_trainer_command_is_a_valid_train_command(compose: dict) -> None:
    from lgrl_trainer.cli import build_parser

    script = interpolate(trainer_shell_command(compose["services"]["trainer"]))
    words = shlex.split(script.replace("${HOSTNAME}", "3f2a9c1b7d4e"))
    assert words[:3] == ["exec", "lgrl-trainer", "train"]
    args = build_parser(words[2:]).parse_args(words[2:])
    assert args.command == "train"
    assert args.planner_url == "http://planner:8000"
    assert args.run_dir == "/runs/3f2a9c1b7d4e"
    assert args.resume is True
    assert args.method == "lgrl"
