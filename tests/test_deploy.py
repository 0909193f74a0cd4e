"""The compose deployment: it resolves under a real Compose implementation, refuses to resolve
without its secrets, and has the shape the README describes (api + scalable workers +
PostgreSQL + Redis, health checks, one shared data volume, settings that exist).

The validator is `docker compose` when the plugin is installed, else the Docker Compose v2
binary shipped by the `compose-go` package; without either the validation tests skip and the
structure tests still read the authored YAML.
"""

from __future__ import annotations

import importlib.util
import json
import os
import re
import shutil
import subprocess
from fnmatch import fnmatch
from pathlib import Path

import pytest
import yaml

from api.settings import Settings
from workers.settings import WorkerSettings

ROOT = Path(__file__).resolve().parents[1]
COMPOSE_FILE = ROOT / "docker-compose.yml"
ENV_EXAMPLE = ROOT / "deploy" / "mollsvc.env.example"
TOKENS = (
    '{"adm-test": {"role": "admin"}, "veh-test": {"role": "vehicle", "mission": "m0123456789ab"}}'
)
REQUIRED_ENV = {"MOLLSVC_TOKENS": TOKENS, "POSTGRES_PASSWORD": "test-password"}
# the caller's own deployment variables must not leak into what is being checked
OWN_PREFIXES = ("MOLLSVC_", "POSTGRES_", "COMPOSE_", "ZENOH_")
CORE_SERVICES = {"api", "worker", "postgres", "redis"}
APP_SERVICES = ("api", "worker")
DATA_DIR = "/data"


def _compose_command() -> tuple[list[str] | None, str]:
    """The Compose CLI to validate with, or None and why there is none."""
    docker = shutil.which("docker")
    if docker and _runs([docker, "compose", "version"]):
        return [docker, "compose"], ""
    # compose-go bundles the Docker Compose v2 binary beside its package; its `docker-compose`
    # console script is a wrapper that always exits 0, so call the binary itself
    spec = importlib.util.find_spec("compose")
    if spec and spec.submodule_search_locations:
        binary = Path(next(iter(spec.submodule_search_locations))) / "docker-compose"
        if binary.is_file() and _runs([str(binary), "version"], expect="Docker Compose version v2"):
            return [str(binary)], ""
    return None, (
        "no Compose validator: the docker compose plugin is not installed and the compose-go "
        "package (pip install compose-go: Docker Compose v2, linux x86-64) is not in this "
        "environment or does not run here"
    )


def _runs(command: list[str], expect: str = "") -> bool:
    try:
        done = subprocess.run(command, capture_output=True, text=True, timeout=30)
    except OSError:
        return False
    return done.returncode == 0 and expect in done.stdout


@pytest.fixture(scope="session")
def compose() -> list[str]:
    command, reason = _compose_command()
    if command is None:
        pytest.skip(reason)
    return command


def run_compose(
    compose: list[str],
    *args: str,
    env: dict[str, str] | None = None,
    env_file: Path | str = os.devnull,
) -> subprocess.CompletedProcess:
    """`compose -f docker-compose.yml ARGS` with exactly `env` as deployment variables (no
    `.env` from the checkout unless `env_file` names one)."""
    clean = {k: v for k, v in os.environ.items() if not k.startswith(OWN_PREFIXES)}
    clean.update(REQUIRED_ENV if env is None else env)
    return subprocess.run(
        [
            *compose,
            "--project-directory",
            str(ROOT),
            "-f",
            str(COMPOSE_FILE),
            "--env-file",
            str(env_file),
            *args,
        ],
        capture_output=True,
        text=True,
        env=clean,
        cwd=ROOT,
        timeout=60,
    )


def resolve(compose: list[str], *args: str, **kwargs) -> dict:
    done = run_compose(compose, *args, "config", "--format", "json", **kwargs)
    assert done.returncode == 0, done.stderr
    return json.loads(done.stdout)


@pytest.fixture(scope="session")
def authored() -> dict:
    """docker-compose.yml as written (anchors merged, nothing interpolated)."""
    return yaml.safe_load(COMPOSE_FILE.read_text())


@pytest.fixture(scope="session")
def resolved(compose: list[str]) -> dict:
    """The configuration as Compose resolves it with the required variables set."""
    return resolve(compose)


@pytest.fixture(params=["authored", "resolved"])
def config(request: pytest.FixtureRequest) -> dict:
    return request.getfixturevalue(request.param)


def environment(service: dict) -> dict[str, str]:
    env = service.get("environment") or {}
    if isinstance(env, list):
        env = dict(item.split("=", 1) for item in env)
    return {k: str(v) for k, v in env.items()}


def volume_mounts(service: dict) -> dict[str, str]:
    """Mount target → source for every volume of the service (short or long syntax)."""
    mounts = {}
    for volume in service.get("volumes") or []:
        if isinstance(volume, str):
            source, target = volume.split(":")[:2]
        else:
            source, target = volume.get("source"), volume["target"]
        mounts[target] = source
    return mounts


def health_test(service: dict) -> str:
    test = service["healthcheck"]["test"]
    return " ".join(test) if isinstance(test, list) else test


# --- validation by Compose ------------------------------------------------------------------


def test_compose_file_validates_with_the_required_variables_set(compose: list[str]) -> None:
    done = run_compose(compose, "config", "--quiet")
    assert done.returncode == 0, done.stderr


@pytest.mark.parametrize("missing", sorted(REQUIRED_ENV))
def test_compose_file_refuses_to_resolve_without_a_required_variable(
    compose: list[str], missing: str
) -> None:
    env = {k: v for k, v in REQUIRED_ENV.items() if k != missing}
    done = run_compose(compose, "config", "--quiet", env=env)
    assert done.returncode != 0
    assert f"required variable {missing} is missing a value" in done.stderr


def test_example_env_file_resolves(compose: list[str]) -> None:
    resolved = resolve(compose, env={}, env_file=ENV_EXAMPLE)
    tokens = environment(resolved["services"]["api"])["MOLLSVC_TOKENS"]
    assert {grant["role"] for grant in json.loads(tokens).values()} <= {
        "admin",
        "analyst",
        "vehicle",
    }


def test_zenoh_profile_adds_the_router_and_turns_the_bridge_on(compose: list[str]) -> None:
    env = {**REQUIRED_ENV, "COMPOSE_PROFILES": "zenoh", "MOLLSVC_ZENOH": "true"}
    services = resolve(compose, env=env)["services"]
    assert set(services) == {*CORE_SERVICES, "zenohd"}
    api = environment(services["api"])
    assert api["MOLLSVC_ZENOH"] == "true"
    assert json.loads(api["MOLLSVC_ZENOH_CONNECT"]) == ["tcp/zenohd:7447"]
    assert any(port["target"] == 7447 for port in services["zenohd"]["ports"])


def test_zenoh_router_is_off_without_its_profile(resolved: dict) -> None:
    assert set(resolved["services"]) == CORE_SERVICES
    assert environment(resolved["services"]["api"])["MOLLSVC_ZENOH"] == "false"


def test_resolved_environment_is_accepted_by_the_settings(
    resolved: dict, monkeypatch: pytest.MonkeyPatch
) -> None:
    for name in [k for k in os.environ if k.startswith("MOLLSVC_")]:
        monkeypatch.delenv(name)
    for name, value in environment(resolved["services"]["api"]).items():
        monkeypatch.setenv(name, value)
    settings = Settings()
    assert settings.tokens["veh-test"].mission == "m0123456789ab"
    assert (settings.host, settings.port) == ("0.0.0.0", 8000)
    assert settings.data_dir == Path(DATA_DIR)
    assert settings.queue_url == "redis://redis:6379/0"
    assert settings.database_url == "postgresql://mollsvc:test-password@postgres:5432/mollsvc"
    assert settings.embedded_worker is False
    assert settings.zenoh_connect == ["tcp/zenohd:7447"]


# --- structure, as authored and as resolved ------------------------------------------------


def test_services_are_api_workers_postgres_redis_and_an_optional_router(config: dict) -> None:
    services = config["services"]
    assert set(services) - {"zenohd"} == CORE_SERVICES
    if "zenohd" in services:
        assert services["zenohd"]["profiles"] == ["zenoh"]
        assert services["zenohd"]["image"].startswith("eclipse/zenoh")
    assert services["postgres"]["image"].startswith("postgres:")
    assert services["redis"]["image"].startswith("redis:")


def test_every_service_has_a_health_check(config: dict) -> None:
    services = config["services"]
    assert "/healthz" in health_test(services["api"])
    assert "urllib" in health_test(services["api"])  # the image has no curl
    assert health_test(services["worker"]).endswith("mollsvc worker --healthcheck")
    assert "pg_isready" in health_test(services["postgres"])
    assert health_test(services["redis"]).endswith("redis-cli ping")


def test_workers_scale_without_a_fixed_name_or_host_ports(config: dict) -> None:
    worker = config["services"]["worker"]
    assert "container_name" not in worker
    assert not worker.get("ports")
    assert worker["command"][:2] == ["mollsvc", "worker"]
    assert "--threads" in worker["command"]


def test_api_and_workers_share_one_data_volume(config: dict) -> None:
    services = config["services"]
    sources = {volume_mounts(services[name]).get(DATA_DIR) for name in APP_SERVICES}
    assert len(sources) == 1
    (source,) = sources
    assert source in config["volumes"]
    for name in APP_SERVICES:
        assert environment(services[name])["MOLLSVC_DATA_DIR"] == DATA_DIR


def test_api_and_workers_wait_for_healthy_postgres_and_redis(config: dict) -> None:
    for name in APP_SERVICES:
        depends = config["services"][name]["depends_on"]
        assert {dep: depends[dep]["condition"] for dep in ("postgres", "redis")} == {
            "postgres": "service_healthy",
            "redis": "service_healthy",
        }


def test_every_service_restarts(config: dict) -> None:
    for name, service in config["services"].items():
        assert service.get("restart") in ("always", "unless-stopped"), name


def test_redis_keeps_queued_jobs_in_an_append_only_file(config: dict) -> None:
    redis = config["services"]["redis"]
    command = " ".join(redis["command"])
    assert "--appendonly yes" in command
    assert "/data" in volume_mounts(redis)


def test_api_and_workers_use_postgres_and_the_redis_queue(config: dict) -> None:
    api, worker = (environment(config["services"][name]) for name in APP_SERVICES)
    for env in (api, worker):
        assert re.fullmatch(
            r"postgresql://mollsvc:.+@postgres:5432/mollsvc", env["MOLLSVC_DATABASE_URL"]
        )
        assert env["MOLLSVC_QUEUE_URL"] == "redis://redis:6379/0"
    assert api["MOLLSVC_EMBEDDED_WORKER"] == "false"
    assert {"MOLLSVC_TOKENS", "MOLLSVC_REGISTER_SAMPLE", "MOLLSVC_ZENOH"} <= set(api)


def test_every_mollsvc_variable_names_a_setting(config: dict) -> None:
    """Settings ignore unknown names, so a misspelt variable would be dropped silently."""
    fields = {"api": Settings.model_fields, "worker": WorkerSettings.model_fields}
    for name, known in fields.items():
        names = [k for k in environment(config["services"][name]) if k.startswith("MOLLSVC_")]
        assert names
        assert [k for k in names if k.removeprefix("MOLLSVC_").lower() not in known] == []


# --- the image --------------------------------------------------------------------------------


def dockerfile_instructions() -> list[tuple[str, str]]:
    text = re.sub(r"\\\n", " ", (ROOT / "Dockerfile").read_text())
    lines = [line.strip() for line in text.splitlines()]
    return [tuple(line.split(maxsplit=1)) for line in lines if line and not line.startswith("#")]


def test_image_is_python_slim_non_root_serving_on_8000() -> None:
    instructions = dockerfile_instructions()
    assert instructions[0] == ("FROM", "python:3.11-slim")
    users = [arg for op, arg in instructions if op == "USER"]
    assert users and users[-1] not in ("root", "0")
    assert ("EXPOSE", "8000") in instructions
    assert ("VOLUME", DATA_DIR) in instructions
    assert [arg for op, arg in instructions if op == "CMD"] == ['["mollsvc", "serve"]']


def test_image_copies_only_sources_the_build_context_keeps() -> None:
    ignored = [
        line.strip()
        for line in (ROOT / ".dockerignore").read_text().splitlines()
        if line.strip() and not line.startswith("#")
    ]
    assert {".git", ".venv", "mollsvc-data"} <= set(ignored)
    sources = [
        source
        for op, arg in dockerfile_instructions()
        if op == "COPY"
        for source in arg.split()[:-1]
    ]
    assert sources
    for source in sources:
        assert (ROOT / source).exists(), source
        assert not any(fnmatch(source, pattern) for pattern in ignored), source
