"""docker/: what can be checked without Docker (it cannot run on the development machines).

The compose file parses and names only services, stages, volumes, secrets and files that
exist; every command it runs parses with the real command-line parsers; every MAPDREAM_*
variable is a real setting; the images run non-root with health checks, and their
commands are the ones the README documents.
"""

from __future__ import annotations

import json
import re
import subprocess
import tomllib
from pathlib import Path

import pytest
import yaml

from mapdream_server.settings import ENV_PREFIX, ServerSettings

ROOT = Path(__file__).resolve().parents[1]
DOCKER = ROOT / "docker"
SERVICES = {"zenoh-router", "server", "trainer", "robot"}
EXTRA_VARIABLES = {"MAPDREAM_ADMIN_TOKEN_FILE"}  # docker/entrypoint.sh's, not a setting
TRAINER_COMMAND = (
    "mapdream-trainer rft --init /checkpoints/default --out /runs/rft "
    "--push http://server:8000 --admin-token-file /run/secrets/admin_token"
)


@pytest.fixture(scope="module")
def compose() -> dict:
    return yaml.safe_load((DOCKER / "compose.yaml").read_text())


def _stages(dockerfile: Path) -> dict[str, dict]:
    """Per build stage: its base, its effective USER, HEALTHCHECK, CMD and COPY sources."""
    stages: dict[str, dict] = {}
    current: dict | None = None
    text = re.sub(r"\\\n", " ", dockerfile.read_text())  # join continued lines
    for line in text.splitlines():
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        word, _, rest = line.partition(" ")
        word = word.upper()
        if word == "FROM":
            parts = rest.split()
            base = parts[0]
            inherited = stages.get(base, {"user": "root", "healthcheck": None, "cmd": None})
            name = parts[2] if len(parts) > 2 and parts[1].upper() == "AS" else base
            current = {**inherited, "base": base, "copies": []}
            stages[name] = current
        elif current is None:
            continue
        elif word == "USER":
            current["user"] = rest.strip()
        elif word == "HEALTHCHECK":
            current["healthcheck"] = None if rest.strip() == "NONE" else rest
        elif word == "CMD":
            current["cmd"] = json.loads(rest)
        elif word == "COPY" and "--from" not in rest:
            sources = [p for p in rest.split() if not p.startswith("--")][:-1]
            current["copies"].extend(sources)
    return stages


def test_compose_names_only_services_and_files_that_exist(compose):
    services = compose["services"]
    assert set(services) == SERVICES
    volumes, secrets = set(compose["volumes"]), set(compose["secrets"])
    for name, service in services.items():
        for dependency in service.get("depends_on", {}):
            assert dependency in services, f"{name} depends on unknown {dependency}"
        for mount in service.get("volumes", []):
            source = mount.split(":")[0]
            assert source in volumes, f"{name} mounts undeclared volume {source}"
        for secret in service.get("secrets", []):
            assert secret in secrets, f"{name} uses undeclared secret {secret}"
        build = service.get("build")
        if build is None:
            assert "image" in service, name
            continue
        context = (DOCKER / build["context"]).resolve()
        dockerfile = context / build["dockerfile"]
        assert context == ROOT and dockerfile.is_file(), f"{name}: {dockerfile}"
        assert build["target"] in _stages(dockerfile), f"{name}: no stage {build['target']}"
    assert compose["secrets"]["admin_token"] == {"environment": "MAPDREAM_ADMIN_TOKEN"}


def test_every_mapdream_variable_is_a_real_setting(compose):
    known = {f"{ENV_PREFIX}{name.upper()}" for name in ServerSettings.model_fields}
    known |= EXTRA_VARIABLES
    texts = [(DOCKER / name).read_text() for name in ("Dockerfile.cpu", "Dockerfile.cuda")]
    texts.append(json.dumps(compose))
    used = {v for text in texts for v in re.findall(r"MAPDREAM_[A-Z_]+", text)}
    assert used and used <= known, sorted(used - known)
    server_env = compose["services"]["server"]["environment"]
    ServerSettings(**{k[len(ENV_PREFIX) :].lower(): v for k, v in server_env.items()
                      if k not in EXTRA_VARIABLES})  # fmt: skip


def test_the_services_run_commands_that_parse(compose):
    from mapdream_client.cli import build_parser as client_parser
    from mapdream_trainer.cli import build_parser as trainer_parser

    trainer = compose["services"]["trainer"]["command"]
    assert " ".join(trainer) == TRAINER_COMMAND
    trainer_parser().parse_args(trainer[1:])
    robot = compose["services"]["robot"]["command"]
    assert robot[0] == "mapdream-client"
    args = client_parser().parse_args(robot[1:])
    assert args.sim and args.zenoh == ["tcp/zenoh-router:7447"]


def test_the_images_run_the_documented_commands_as_non_root_with_health_checks():
    scripts = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["scripts"]
    readme = (ROOT / "README.md").read_text()
    targets = [
        ("Dockerfile.cpu", "server"),
        ("Dockerfile.cpu", "sim"),
        ("Dockerfile.cuda", "server"),
    ]
    for filename, target in targets:
        stage = _stages(DOCKER / filename)[target]
        assert stage["user"] not in ("root", "0", ""), f"{filename}:{target} runs as root"
        command = stage["cmd"][0]
        assert command in scripts and command in readme, f"{filename}:{target}: {command}"
        for source in stage["copies"]:
            assert (ROOT / source).exists(), f"{filename} copies missing {source}"
        if target == "server":
            assert "/readyz" in (stage["healthcheck"] or ""), f"{filename} has no health check"
            assert stage["cmd"] == ["mapdream-server"]
    for filename in ("Dockerfile.cpu", "Dockerfile.cuda"):
        assert (DOCKER / f"{filename}.dockerignore").is_file()


def test_the_compose_health_checks_and_volumes(compose):
    services = compose["services"]
    assert "/readyz" in " ".join(services["server"]["healthcheck"]["test"])
    assert services["zenoh-router"]["healthcheck"]["test"]
    assert "checkpoints:/checkpoints" in services["server"]["volumes"]
    assert services["server"]["environment"]["MAPDREAM_CHECKPOINT_DIR"] == "/checkpoints/default"
    for name in ("trainer", "robot"):
        assert services[name]["depends_on"]["server"]["condition"] == "service_healthy"


def test_the_entrypoint_is_posix_shell_and_passes_the_command_on(tmp_path):
    script = DOCKER / "entrypoint.sh"
    subprocess.run(["sh", "-n", str(script)], check=True, timeout=10)
    token = tmp_path / "token"
    token.write_text("s3cret\n")
    env = {"PATH": "/usr/bin:/bin", "MAPDREAM_ADMIN_TOKEN_FILE": str(token)}
    show = 'echo "$MAPDREAM_ADMIN_TOKEN:${MAPDREAM_ADMIN_TOKEN_FILE:-}"'
    out = subprocess.run(
        ["sh", str(script), "sh", "-c", show],
        env=env, capture_output=True, text=True, timeout=10, check=True,
    )  # fmt: skip
    assert out.stdout.strip() == "s3cret:"
    env["MAPDREAM_ADMIN_TOKEN_FILE"] = str(tmp_path / "missing")
    failed = subprocess.run(["sh", str(script), "true"], env=env, capture_output=True, timeout=10)
    assert failed.returncode == 1 and b"not readable" in failed.stderr
