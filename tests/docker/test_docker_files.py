"""docker/: the Dockerfile, compose file, entrypoint and health check agree with the settings,
the CLI and the README (fast; the image itself is built by test_image.py, marked slow)."""

from __future__ import annotations

import http.server
import importlib.util
import json
import os
import re
import shlex
import socket
import subprocess
import sys
import threading
from collections.abc import Iterator
from pathlib import Path
from types import ModuleType
from typing import Any

import pytest
import yaml
from pydantic import BaseModel

from server.cli import COMMANDS, build_parser
from server.settings import Settings, load_settings
from sim.zenoh_session import COMMAND_TOPIC, GRIPPER_TOPIC, STATE_TOPIC

REPO = Path(__file__).resolve().parents[2]
DOCKER = REPO / "docker"
# Read by the entrypoint only (never reach Settings).
CONTAINER_ONLY_ENV = {"REPLICA_API_TOKEN_FILE", "REPLICA_HEALTHZ_URL_FILE"}
TOKEN = "t" * 24


# --- helpers -----------------------------------------------------------------------------------


def parse_dockerfile(text: str) -> list[tuple[str, str]]:
    """(INSTRUCTION, arguments) pairs, continuation lines joined, comments dropped."""
    out: list[tuple[str, str]] = []
    pending = ""
    for raw in text.splitlines():
        line = raw.strip()
        if not pending and (not line or line.startswith("#")):
            continue
        if pending and line.startswith("#"):
            continue
        if line.endswith("\\"):
            pending += line[:-1] + " "
            continue
        full = pending + line
        pending = ""
        word, _, rest = full.partition(" ")
        out.append((word.upper(), rest.strip()))
    assert not pending, "the Dockerfile ends inside a continued line"
    return out


def stages(instructions: list[tuple[str, str]]) -> list[dict[str, Any]]:
    """One dict per FROM: base, name, and its instructions."""
    out: list[dict[str, Any]] = []
    for word, rest in instructions:
        if word == "FROM":
            parts = rest.split()
            name = parts[2] if len(parts) == 3 and parts[1].upper() == "AS" else None
            out.append({"base": parts[0], "name": name, "body": []})
        elif out:
            out[-1]["body"].append((word, rest))
    return out


def env_pairs(rest: str) -> dict[str, str]:
    return dict(item.split("=", 1) for item in shlex.split(rest))


def settings_path_exists(env_name: str) -> bool:
    """True when REPLICA_A__B names field a.b of Settings (nested models followed)."""
    if not env_name.startswith("REPLICA_"):
        return False
    model: type[BaseModel] = Settings
    parts = env_name[len("REPLICA_") :].lower().split("__")
    for i, part in enumerate(parts):
        field = model.model_fields.get(part)
        if field is None:
            return False
        if i < len(parts) - 1:
            nested = field.annotation
            if not (isinstance(nested, type) and issubclass(nested, BaseModel)):
                return False
            model = nested
    return True


def interpolate(value: str, env: dict[str, str]) -> str:
    """Compose's `${VAR}`, `${VAR:-default}` and `${VAR:?error}` (all the file uses)."""

    def one(m: re.Match[str]) -> str:
        name, op, arg = m.group(1), m.group(2), m.group(3) or ""
        if env.get(name):
            return env[name]
        if op == ":?":
            raise AssertionError(f"compose requires {name}: {arg}")
        return arg if op == ":-" else ""

    return re.sub(r"\$\{([A-Z_][A-Z0-9_]*)(?:(:-|:\?)([^}]*))?\}", one, value)


def load_script(name: str) -> ModuleType:
    spec = importlib.util.spec_from_file_location(f"docker_{name}", DOCKER / f"{name}.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def dockerfile() -> list[dict[str, Any]]:
    return stages(parse_dockerfile((DOCKER / "Dockerfile").read_text()))


@pytest.fixture(scope="module")
def runtime(dockerfile: list[dict[str, Any]]) -> dict[str, Any]:
    return dockerfile[-1]


@pytest.fixture(scope="module")
def compose() -> dict[str, Any]:
    return yaml.safe_load((DOCKER / "compose.yaml").read_text())


def last(stage: dict[str, Any], word: str) -> str:
    found = [rest for w, rest in stage["body"] if w == word]
    assert found, f"the runtime stage has no {word}"
    return found[-1]


def runtime_env(stage: dict[str, Any]) -> dict[str, str]:
    env: dict[str, str] = {}
    for word, rest in stage["body"]:
        if word == "ENV":
            env.update(env_pairs(rest))
    return env


def copy_destinations(stage: dict[str, Any]) -> dict[str, str]:
    out = {}
    for word, rest in stage["body"]:
        if word == "COPY" and not rest.startswith("--from"):
            src, dst = rest.split()
            out[src] = dst
    return out


# --- Dockerfile --------------------------------------------------------------------------------


def test_dockerfile_is_multi_stage_on_a_base_argument() -> None:
    instructions = parse_dockerfile((DOCKER / "Dockerfile").read_text())
    known = {"ARG", "FROM", "ENV", "RUN", "COPY", "WORKDIR", "USER", "VOLUME", "EXPOSE"}
    known |= {"HEALTHCHECK", "ENTRYPOINT", "CMD", "LABEL"}
    assert {w for w, _ in instructions} <= known
    word, rest = instructions[0]
    assert word == "ARG" and rest.startswith("BASE=")
    default = rest.split("=", 1)[1]
    assert re.fullmatch(r"python:3\.1[1-9][\w.-]*-slim[\w.-]*", default), default
    all_stages = stages(instructions)
    assert len(all_stages) >= 2
    names: list[str] = []
    for stage in all_stages:
        assert stage["base"] == "${BASE}" or stage["base"] in names, stage["base"]
        for w, r in stage["body"]:
            if w == "COPY" and r.startswith("--from="):
                assert r.split()[0].split("=", 1)[1] in names, r
        assert stage["name"] and stage["name"] not in names
        names.append(stage["name"])


def test_runtime_stage_serves_as_a_non_root_user(runtime: dict[str, Any]) -> None:
    assert last(runtime, "USER") not in ("root", "0", "")
    assert json.loads(last(runtime, "CMD")) == ["replica", "serve"]
    assert "serve" in COMMANDS
    args = build_parser(["serve"]).parse_args(["serve"])
    assert args._module == COMMANDS["serve"][0]
    entry = json.loads(last(runtime, "ENTRYPOINT"))
    assert entry == [copy_destinations(runtime)["docker/entrypoint.py"]]


def test_ports_volume_and_env_agree_with_settings(
    runtime: dict[str, Any], monkeypatch: pytest.MonkeyPatch
) -> None:
    env = runtime_env(runtime)
    exposed = {int(p.split("/")[0]) for p in last(runtime, "EXPOSE").split()}
    fields = Settings.model_fields
    # Only the REST port: the UI is served at /ui/ there, behind the login; Viser's own port
    # binds to the container's loopback and must not be exposed.
    assert exposed == {fields["port"].default} == {int(env["REPLICA_PORT"])}
    assert int(env["REPLICA_UI_PORT"]) == fields["ui_port"].default
    assert int(env["REPLICA_UI_PORT"]) not in exposed
    assert json.loads(last(runtime, "VOLUME")) == [env["REPLICA_DATA_DIR"]] == ["/data"]
    replica_env = {k: v for k, v in env.items() if k.startswith("REPLICA_")}
    assert all(settings_path_exists(k) for k in replica_env), replica_env
    for name in list(os.environ):
        if name.startswith("REPLICA_"):
            monkeypatch.delenv(name)
    for k, v in replica_env.items():
        monkeypatch.setenv(k, v)
    settings = load_settings()
    assert settings.host == "0.0.0.0" and settings.data_dir == Path("/data")
    assert env["MUJOCO_GL"] in ("egl", "osmesa")


def test_runtime_installs_offscreen_gl(runtime: dict[str, Any]) -> None:
    runs = " ".join(rest for word, rest in runtime["body"] if word == "RUN")
    for package in ("libosmesa6", "libegl1", "libgl1-mesa-dri"):
        assert re.search(rf"\b{re.escape(package)}\b", runs), package


def test_healthcheck_runs_the_copied_script_on_healthz(runtime: dict[str, Any]) -> None:
    rest = last(runtime, "HEALTHCHECK")
    assert "--start-period=" in rest and "--timeout=" in rest
    command = json.loads(rest[rest.index("CMD") + 3 :])
    assert command == [copy_destinations(runtime)["docker/healthcheck.py"]]
    assert "/healthz" in (DOCKER / "healthcheck.py").read_text()


def test_copied_paths_exist_and_pass_dockerignore(dockerfile: list[dict[str, Any]]) -> None:
    included = {
        line[1:].strip()
        for line in (REPO / ".dockerignore").read_text().splitlines()
        if line.startswith("!")
    }
    for stage in dockerfile:
        for word, rest in stage["body"]:
            if word == "COPY" and not rest.startswith("--from"):
                *sources, _ = rest.split()
                for src in sources:
                    assert (REPO / src).exists(), src
                    assert src in included, f"{src} is excluded by .dockerignore"


def test_test_image_script_parses() -> None:
    subprocess.run(["bash", "-n", str(DOCKER / "test-image.sh")], check=True)


# --- compose -----------------------------------------------------------------------------------


def test_compose_builds_this_dockerfile_and_keeps_data(
    compose: dict[str, Any], runtime: dict[str, Any]
) -> None:
    services = compose["services"]
    assert {"replica", "zenoh-router", "zenoh-bridge-ros2dds", "robot-sim"} <= set(services)
    replica = services["replica"]
    build = replica["build"]
    assert (DOCKER / build["context"] / build["dockerfile"]).resolve() == DOCKER / "Dockerfile"
    container_ports = {int(str(p).rsplit(":", 1)[1]) for p in replica["ports"]}
    assert container_ports == {int(p) for p in last(runtime, "EXPOSE").split()}
    assert [v.split(":")[1] for v in replica["volumes"]] == ["/data"]
    assert replica["volumes"][0].split(":")[0] in compose["volumes"]


def test_compose_settings_connect_replica_to_the_router(
    compose: dict[str, Any], monkeypatch: pytest.MonkeyPatch
) -> None:
    services = compose["services"]
    env = services["replica"]["environment"]
    assert all(settings_path_exists(k) for k in env), env
    with pytest.raises(AssertionError, match="REPLICA_API_TOKEN"):
        interpolate(env["REPLICA_API_TOKEN"], {})
    for name in list(os.environ):
        if name.startswith("REPLICA_"):
            monkeypatch.delenv(name)
    shell = {"REPLICA_API_TOKEN": TOKEN, "CELL_NAMESPACE": "cell1"}
    for k, v in env.items():
        monkeypatch.setenv(k, interpolate(str(v), shell))
    settings = load_settings()
    assert settings.backend == "zenoh" and settings.api_token == TOKEN
    assert settings.zenoh.mode == "client" and settings.zenoh.namespace_prefix == "cell1"
    router = services["zenoh-router"]["command"]
    listen_port = router[router.index("--listen") + 1].rsplit(":", 1)[1]
    assert settings.zenoh.connect == [f"tcp/zenoh-router:{listen_port}"]
    published = {str(p).rsplit(":", 1)[1] for p in services["zenoh-router"]["ports"]}
    assert listen_port in published


def test_compose_bridge_is_on_the_host_network_and_reaches_the_router(
    compose: dict[str, Any],
) -> None:
    services = compose["services"]
    bridge = services["zenoh-bridge-ros2dds"]
    assert bridge["profiles"] == ["ros2"] and bridge["network_mode"] == "host"
    cmd = bridge["command"]
    assert cmd[cmd.index("--mode") + 1] == "client"  # a router-mode bridge would listen on 7447
    host_ports = {
        str(p).rsplit(":", 1)[0].split(":")[-1] for p in services["zenoh-router"]["ports"]
    }
    connect = cmd[cmd.index("--connect") + 1]
    assert re.fullmatch(r"tcp/127\.0\.0\.1:(\d+)", connect)
    assert connect.rsplit(":", 1)[1] in host_ports
    assert interpolate(cmd[cmd.index("--namespace") + 1], {"CELL_NAMESPACE": "cell1"}) == "/cell1"
    mounted = [v.split(":") for v in bridge["volumes"]]
    assert [m[1] for m in mounted] == [cmd[cmd.index("--config") + 1]]
    config = (DOCKER / mounted[0][0]).read_text()
    for topic in (STATE_TOPIC, COMMAND_TOPIC, GRIPPER_TOPIC):
        assert f'".*/{topic}"' in config, topic


def test_compose_robot_sim_command_parses_with_the_cli(compose: dict[str, Any]) -> None:
    sim = compose["services"]["robot-sim"]
    assert sim["profiles"] == ["sim"] and sim["healthcheck"] == {"disable": True}
    argv = [interpolate(str(a), {"CELL_NAMESPACE": "cell1"}) for a in sim["command"]]
    assert argv[0] == "replica"
    args = build_parser(argv[1:]).parse_args(argv[1:])
    assert args.zenoh_mode == "client" and args.namespace_prefix == "cell1"
    replica_env = compose["services"]["replica"]["environment"]
    assert args.zenoh_connect == json.loads(replica_env["REPLICA_ZENOH__CONNECT"])


# --- README and docs ---------------------------------------------------------------------------


def test_readme_and_docs_agree_with_the_image() -> None:
    readme = (REPO / "README.md").read_text()
    assert "\n## Deploy with Docker\n" in readme
    section = readme.split("\n## Deploy with Docker\n", 1)[1]
    assert "docs/docker.md" in section and "docker/Dockerfile" in section
    docs = (REPO / "docs" / "docker.md").read_text()
    for text in (section, docs):
        assert "8000" in text and "/data" in text
        assert "8080:8080" not in text, "Viser's port is not published (the UI is at /ui/)"
        assert "REPLICA_API_TOKEN" in text
    assert "docker/test-image.sh" in docs and "docker/compose.yaml" in docs
    for name in set(re.findall(r"\bREPLICA_[A-Z0-9_]*[A-Z0-9]", section + docs)):
        assert name in CONTAINER_ONLY_ENV or settings_path_exists(name), name


class _ComposeLoader(yaml.SafeLoader):
    """PyYAML plus compose's `!reset` tag (used by the override shown in the docs)."""


_ComposeLoader.add_constructor("!reset", lambda loader, node: None)


def test_docs_compose_override_names_real_services_and_settings(compose: dict[str, Any]) -> None:
    docs = (REPO / "docs" / "docker.md").read_text()
    blocks = re.findall(r"```yaml\n(.*?)```", docs, flags=re.S)
    assert blocks, "docs/docker.md shows no compose override"
    for block in blocks:
        override = yaml.load(block, Loader=_ComposeLoader)  # a SafeLoader subclass
        assert set(override["services"]) <= set(compose["services"])
        for service in override["services"].values():
            assert service.get("network_mode") == "host"
            for name in service.get("environment", {}):
                assert settings_path_exists(name), name


# --- entrypoint and health check ---------------------------------------------------------------


def run_entrypoint(args: list[str], tmp_path: Path, **env: str) -> subprocess.CompletedProcess[str]:
    base = {k: v for k, v in os.environ.items() if not k.startswith("REPLICA_")}
    base["PATH"] = f"{Path(sys.executable).parent}{os.pathsep}{base.get('PATH', '')}"
    base.update(REPLICA_DATA_DIR=str(tmp_path / "data"))
    base.update(REPLICA_HEALTHZ_URL_FILE=str(tmp_path / "healthz-url"))
    base.update(env)
    return subprocess.run(
        [sys.executable, str(DOCKER / "entrypoint.py"), *args],
        env=base,
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )


def test_entrypoint_refuses_all_interfaces_without_a_token(tmp_path: Path) -> None:
    done = run_entrypoint([], tmp_path, REPLICA_HOST="0.0.0.0")
    assert done.returncode == 78
    assert "refusing to start" in done.stderr and "REPLICA_API_TOKEN" in done.stderr
    done = run_entrypoint(["serve", "--host", "10.0.0.5"], tmp_path, REPLICA_HOST="127.0.0.1")
    assert done.returncode == 78 and "10.0.0.5" in done.stderr
    missing = tmp_path / "missing"
    done = run_entrypoint([], tmp_path, REPLICA_API_TOKEN_FILE=str(missing))
    assert done.returncode == 78 and str(missing) in done.stderr
    done = run_entrypoint([], tmp_path, REPLICA_HOST="0.0.0.0", REPLICA_API_TOKEN="short")
    assert done.returncode == 78 and "api_token" in done.stderr


def test_entrypoint_starts_serve_with_a_token_or_on_loopback(tmp_path: Path) -> None:
    done = run_entrypoint(["--help"], tmp_path, REPLICA_HOST="0.0.0.0", REPLICA_API_TOKEN=TOKEN)
    assert done.returncode == 0, done.stderr
    assert "--ui-port" in done.stdout  # `replica serve --help` ran
    url_file = tmp_path / "healthz-url"
    assert url_file.read_text().strip() == "http://127.0.0.1:8000/healthz"
    secret = tmp_path / "token"
    secret.write_text(TOKEN + "\n")
    done = run_entrypoint(
        ["serve", "--port", "9123", "--help"],
        tmp_path,
        REPLICA_HOST="::",
        REPLICA_API_TOKEN_FILE=str(secret),
    )
    assert done.returncode == 0, done.stderr
    assert url_file.read_text().strip() == "http://[::1]:9123/healthz"
    done = run_entrypoint(["replica", "serve", "--help"], tmp_path, REPLICA_HOST="127.0.0.1")
    assert done.returncode == 0, done.stderr


def test_entrypoint_runs_other_commands_as_given(tmp_path: Path) -> None:
    done = run_entrypoint(
        [sys.executable, "-c", "import os; print(os.environ.get('REPLICA_API_TOKEN'))"],
        tmp_path,
        REPLICA_HOST="0.0.0.0",
    )
    assert done.returncode == 0 and done.stdout.strip() == "None"
    done = run_entrypoint(["no-such-command-here"], tmp_path)
    assert done.returncode == 127 and "no-such-command-here" in done.stderr


def test_entrypoint_helpers() -> None:
    ep = load_script("entrypoint")
    assert ep.command_line([]) == ["replica", "serve"]
    assert ep.command_line(["--port", "1"]) == ["replica", "serve", "--port", "1"]
    assert ep.command_line(["serve"]) == ["replica", "serve"]
    assert ep.command_line(["replica", "bench", "mapping"]) == ["replica", "bench", "mapping"]
    for host in ("127.0.0.1", "127.8.0.1", "::1", "[::1]", "localhost"):
        assert ep.is_loopback(host), host
    for host in ("0.0.0.0", "::", "10.1.2.3", "replica.example", ""):
        assert not ep.is_loopback(host), host
    assert ep.probe_url("10.1.2.3", 8000) == "http://10.1.2.3:8000/healthz"


class _Health(http.server.BaseHTTPRequestHandler):
    status = 200

    def do_GET(self) -> None:
        code = self.status if self.path == "/healthz" else 404
        self.send_response(code)
        self.end_headers()
        self.wfile.write(b'{"status": "ok"}')

    def log_message(self, *args: object) -> None:
        pass


@pytest.fixture
def health_server() -> Iterator[http.server.HTTPServer]:
    server = http.server.HTTPServer(("127.0.0.1", 0), _Health)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    yield server
    server.shutdown()
    server.server_close()
    thread.join(timeout=5)


def run_healthcheck(tmp_path: Path, **env: str) -> subprocess.CompletedProcess[str]:
    base = {k: v for k, v in os.environ.items() if not k.startswith("REPLICA_")}
    base.update(REPLICA_HEALTHZ_URL_FILE=str(tmp_path / "healthz-url"), **env)
    return subprocess.run(
        [sys.executable, str(DOCKER / "healthcheck.py")],
        env=base,
        capture_output=True,
        text=True,
        timeout=30,
        check=False,
    )


def test_healthcheck_exit_status_follows_healthz(
    tmp_path: Path, health_server: http.server.HTTPServer
) -> None:
    port = health_server.server_address[1]
    assert run_healthcheck(tmp_path, REPLICA_HOST="0.0.0.0", REPLICA_PORT=str(port)).returncode == 0
    (tmp_path / "healthz-url").write_text(f"http://127.0.0.1:{port}/healthz\n")
    assert run_healthcheck(tmp_path, REPLICA_PORT="1").returncode == 0  # the file wins
    _Health.status = 503
    try:
        done = run_healthcheck(tmp_path)
    finally:
        _Health.status = 200
    assert done.returncode == 1 and "HTTP 503" in done.stderr
    (tmp_path / "healthz-url").unlink()
    with socket.socket() as probe:  # a port nobody listens on once closed
        probe.bind(("127.0.0.1", 0))
        closed = str(probe.getsockname()[1])
    done = run_healthcheck(tmp_path, REPLICA_PORT=closed)
    assert done.returncode == 1 and "unhealthy" in done.stderr
