"""docker-compose.yml and deploy/Dockerfile: the compose file validates with
Debian's docker-compose (v1, offline: `config -q`) and has the structure the stack
needs (health checks, depends_on conditions, the internal network, one image with a
command per service, a gpu profile, a vlm-gpu profile serving the VLM with vLLM, a
vlm-cpu profile serving the shipped VLM with `breathvl vlm serve`, Redis behind a
password from a secret that every service sends); the Dockerfile is multi-stage and
runs as a non-root user. No Docker engine is needed."""

from __future__ import annotations

import os
import re
import shlex
import shutil
import subprocess
from pathlib import Path
from typing import Any

import pytest

REPO = Path(__file__).resolve().parents[2]
SERVICES = ("perception", "registration", "vlm", "gateway", "worker")
PORTS = {"perception": 50052, "registration": 50053, "vlm": 50054, "gateway": 50051}


def compose(*args: str) -> subprocess.CompletedProcess[str]:
    exe = shutil.which("docker-compose")
    if exe is None:
        pytest.skip("docker-compose is not installed (Debian package docker-compose, "
                    "installed by `make setup`): the compose file is not validated")
    # the file's own defaults: no BREATHVL_* of the caller's environment
    env = {k: v for k, v in os.environ.items() if not k.startswith("BREATHVL_")}
    return subprocess.run([exe, "-f", "docker-compose.yml", *args], cwd=REPO, env=env,
                          capture_output=True, text=True, timeout=120)


@pytest.fixture(scope="module")
def config() -> dict[str, Any]:
    yaml = pytest.importorskip("yaml")
    res = compose("--profile", "gpu", "--profile", "demo", "--profile", "vlm-gpu",
                  "--profile", "vlm-cpu", "config")
    assert res.returncode == 0, res.stderr
    return dict(yaml.safe_load(res.stdout))


def test_compose_file_validates() -> None:
    res = compose("config", "-q")
    assert res.returncode == 0, res.stderr


def test_every_process_of_the_stack_is_a_service(config: dict[str, Any]) -> None:
    assert {"redis", *SERVICES} <= set(config["services"])


def test_python_services_share_one_image_with_a_command_each(config: dict[str, Any]) -> None:
    svc = config["services"]
    images = {svc[n]["image"] for n in SERVICES}
    assert images == {"breathvl:0.1.0"}
    for n in SERVICES:
        assert svc[n]["build"]["dockerfile"] == "deploy/Dockerfile"
        assert svc[n]["command"] == ["python", "-m", f"services.{n}"]
        assert svc[n]["environment"]["BREATHVL_BIND"] == "0.0.0.0"
        assert svc[n]["environment"]["BREATHVL_REDIS_URL"] == "redis://redis:6379/0"


def test_every_service_has_a_health_check(config: dict[str, Any]) -> None:
    svc = config["services"]
    test = svc["redis"]["healthcheck"]["test"]
    assert test[0] == "CMD-SHELL" and "redis-cli ping" in test[1]
    # authenticated: an unauthenticated PING answers NOAUTH, so it must look for PONG
    assert "REDISCLI_AUTH=" in test[1] and "/run/secrets/redis_password" in test[1]
    assert "grep -q PONG" in test[1]
    for n, port in PORTS.items():
        assert svc[n]["healthcheck"]["test"] == [
            "CMD", "python", "-m", "services.common.healthcheck", str(port)]
        assert svc[n]["environment"].get(
            "BREATHVL_GRPC_PORT" if n == "gateway" else f"BREATHVL_{n.upper()}_PORT") == str(port)
    assert svc["worker"]["healthcheck"]["test"][-1] == "--rq-worker"


def test_gateway_waits_for_healthy_dependencies(config: dict[str, Any]) -> None:
    deps = config["services"]["gateway"]["depends_on"]
    for n in ("redis", "perception", "registration", "vlm"):
        assert deps[n]["condition"] == "service_healthy"
    for n in ("perception", "registration", "vlm", "worker"):
        assert config["services"][n]["depends_on"]["redis"]["condition"] == "service_healthy"


def test_internal_services_are_reachable_only_through_the_gateway(
        config: dict[str, Any]) -> None:
    assert config["networks"]["internal"]["internal"] is True
    svc = config["services"]
    for n in ("redis", "perception", "registration", "vlm", "worker"):
        assert set(svc[n]["networks"]) == {"internal"}, n
        assert "ports" not in svc[n], n
    assert set(svc["gateway"]["networks"]) == {"internal", "public"}
    # docker-compose v1 prints "127.0.0.1:50051:50051/tcp"
    published = {int(str(p["target"] if isinstance(p, dict) else p).rsplit(":", 1)[-1]
                     .split("/")[0]) for p in svc["gateway"]["ports"]}
    assert published == {50051, 8080}
    assert all(str(p).startswith("127.0.0.1:") for p in svc["gateway"]["ports"]
               if not isinstance(p, dict))  # loopback unless BREATHVL_PUBLISH_ADDR says


def test_gateway_token_is_a_secret_and_targets_are_service_names(
        config: dict[str, Any]) -> None:
    gw = config["services"]["gateway"]
    assert [s["source"] for s in gw["secrets"]] == ["api_token", "redis_password"]
    env = gw["environment"]
    assert env["BREATHVL_API_TOKEN_FILE"] == "/run/secrets/api_token"
    assert "BREATHVL_API_TOKEN" not in env
    assert env["BREATHVL_REGISTRATION_TARGET"] == "registration:50053"
    assert env["BREATHVL_VLM_TARGET"] == "vlm:50054"
    assert env["BREATHVL_PERCEPTION_TARGET"] == "perception:50052"
    assert "api_token" in config["secrets"]


def test_redis_persists_with_aof_on_a_named_volume(config: dict[str, Any]) -> None:
    r = config["services"]["redis"]
    assert r["image"].startswith("redis:7")
    cmd = _redis_command(r)
    assert cmd[cmd.index("--appendonly") + 1] == "yes"
    mounts = r["volumes"]
    assert any((m["source"] if isinstance(m, dict) else str(m).split(":")[0]) == "redis-data"
               for m in mounts)
    assert "redis-data" in config["volumes"]


def test_gpu_profile_reserves_an_nvidia_device_for_perception(config: dict[str, Any]) -> None:
    gpu = config["services"]["perception-gpu"]
    assert gpu["profiles"] == ["gpu"]
    dev = gpu["deploy"]["resources"]["reservations"]["devices"][0]
    assert dev["driver"] == "nvidia" and "gpu" in dev["capabilities"]
    assert gpu["environment"]["BREATHVL_ONNX_PROVIDERS"] == \
        "CUDAExecutionProvider,CPUExecutionProvider"
    assert gpu["build"]["args"]["ONNX_GPU"] == "1"
    for n in SERVICES:
        assert "profiles" not in config["services"][n]


def test_dockerfile_is_multi_stage_and_runs_as_non_root() -> None:
    text = (REPO / "deploy" / "Dockerfile").read_text()
    stages = re.findall(r"^FROM\s+(\S+)(?:\s+AS\s+(\S+))?", text, flags=re.M | re.I)
    assert [s[1] for s in stages] == ["builder", "runtime"]
    assert "python:3.11-slim-bookworm" in text
    assert re.search(r"^COPY --from=builder ", text, flags=re.M)
    users = re.findall(r"^USER\s+(\S+)", text, flags=re.M)
    assert users and users[-1].split(":")[0] not in ("root", "0")
    for pkg in ("libegl1", "libegl-mesa0", "libgl1-mesa-dri", "libosmesa6"):
        assert pkg in text
    # the last stage installs the library, the services (its `services` extra, and
    # with VLM=1 the `vlm` extra) and the client
    runtime = text.split("AS runtime", 1)[1]
    assert 'extras="services"; if [ "$VLM" = "1" ]; then extras="services,vlm"; fi' in runtime
    assert '"breathvl[$extras]" breathvl-client' in runtime
    assert re.search(r"^ARG VLM=0$", runtime, flags=re.M)


def test_build_context_leaves_out_the_venv_and_outputs() -> None:
    ignored = (REPO / ".dockerignore").read_text().split()
    assert {".venv", "out", ".git"} <= set(ignored)


def _redis_command(redis: dict[str, Any]) -> list[str]:
    """redis-server's arguments: the command is ``sh -c 'exec docker-entrypoint.sh
    redis-server ...'`` (the password is read from the secret by the shell)."""
    cmd = [str(c) for c in redis["command"]]
    assert cmd[:2] == ["sh", "-c"], cmd
    script = cmd[2].replace("$$", "$")
    assert '[ -n "$pw" ] ||' in script  # an empty secret stops it (no requirepass "")
    words = shlex.split(script.split("; exec ", 1)[1])
    assert words[:2] == ["docker-entrypoint.sh", "redis-server"], words
    return words[2:]


def test_redis_requires_a_password_from_a_secret_and_every_service_sends_it(
        config: dict[str, Any]) -> None:
    svc = config["services"]
    args = _redis_command(svc["redis"])
    assert args[args.index("--requirepass") + 1] == "$pw"
    assert 'pw="$(cat /run/secrets/redis_password)"' in svc["redis"]["command"][2] \
        .replace("$$", "$")
    assert args[args.index("--protected-mode") + 1] == "yes"  # the image's default is no
    assert [s["source"] for s in svc["redis"]["secrets"]] == ["redis_password"]
    assert "redis_password" in config["secrets"]
    users = [n for n, s in svc.items() if "BREATHVL_REDIS_URL" in s.get("environment", {})]
    assert set(SERVICES) <= set(users)
    for n in users:
        env = svc[n]["environment"]
        assert env["BREATHVL_REDIS_PASSWORD_FILE"] == "/run/secrets/redis_password", n
        assert "redis_password" in [s["source"] for s in svc[n]["secrets"]], n
        assert "@" not in env["BREATHVL_REDIS_URL"], n  # no password in the environment


def test_services_put_the_password_file_into_the_redis_url(tmp_path: Path) -> None:
    """What BREATHVL_REDIS_PASSWORD_FILE does in the containers: the URL every
    service connects with carries the password (URL-quoted)."""
    import redis

    from services.common.settings import CommonSettings

    secret = tmp_path / "redis_password"
    secret.write_text("p@ss/w:rd\n")
    s = CommonSettings(redis_url="redis://redis:6379/0", redis_password_file=secret)
    assert s.redis_url == "redis://:p%40ss%2Fw%3Ard@redis:6379/0"
    kw = redis.Redis.from_url(s.redis_url).connection_pool.connection_kwargs
    assert (kw["password"], kw["host"], kw["port"]) == ("p@ss/w:rd", "redis", 6379)


def test_stack_token_writes_the_redis_password_secret_once(tmp_path: Path) -> None:
    import stat
    import sys

    sys.path.insert(0, str(REPO / "scripts"))
    try:
        import stack
    finally:
        sys.path.remove(str(REPO / "scripts"))
    secret = tmp_path / "secrets" / "redis-password"
    stack.ensure_compose_password(secret)
    first = secret.read_text()
    assert len(first.strip()) >= 32
    assert stat.S_IMODE(secret.parent.stat().st_mode) == 0o700
    assert stat.S_IMODE(secret.stat().st_mode) == 0o644  # the containers' users read it
    stack.ensure_compose_password(secret)
    assert secret.read_text() == first  # kept: the running Redis uses it


def _option(command: list[str], flag: str) -> str:
    assert flag in command, f"{flag} missing from {command}"
    return command[command.index(flag) + 1]


def _mounts(service: dict[str, Any]) -> list[tuple[str, str, bool]]:
    """(source, target, read-only) of each volume, whichever form compose printed."""
    out = []
    for m in service.get("volumes", []):
        if isinstance(m, dict):
            out.append((str(m["source"]), str(m["target"]), bool(m.get("read_only"))))
        else:
            parts = str(m).split(":")
            out.append((parts[0], parts[1], len(parts) > 2 and "ro" in parts[2].split(",")))
    return out


def test_vlm_gpu_profile_serves_the_mounted_checkpoint_with_vllm_on_a_gpu(
        config: dict[str, Any]) -> None:
    import json

    vllm = config["services"]["vllm"]
    assert vllm["profiles"] == ["vlm-gpu"]
    assert vllm["image"].startswith("vllm/vllm-openai:v")  # a pinned release, not latest
    dev = vllm["deploy"]["resources"]["reservations"]["devices"][0]
    assert dev["driver"] == "nvidia" and "gpu" in dev["capabilities"]
    # the hospital's checkpoint, read-only, is what vllm serves
    assert any(target == "/models/brea-vl" and ro for _, target, ro in _mounts(vllm))
    cmd = [str(c) for c in vllm["entrypoint"] + vllm["command"]]
    assert cmd[:3] == ["vllm", "serve", "/models/brea-vl"]
    assert "--trust-remote-code" in cmd  # InternVL's own modelling code
    assert int(_option(cmd, "--max-model-len")) >= 2048  # 256 image tokens + prompt + answer
    assert json.loads(_option(cmd, "--limit-mm-per-prompt"))["image"] == 1
    assert _option(cmd, "--structured-outputs-config.backend") == "xgrammar"
    assert _option(cmd, "--port") == "8000" and _option(cmd, "--host") == "0.0.0.0"
    assert vllm["environment"]["HF_HUB_OFFLINE"] == "1"  # nothing is downloaded
    assert "/health" in " ".join(vllm["healthcheck"]["test"])
    assert set(vllm["networks"]) == {"internal"} and "ports" not in vllm
    # the vlm service in the profile asks it, under the name vllm serves
    vo = config["services"]["vlm-openai"]
    assert vo["profiles"] == ["vlm-gpu"]
    assert vo["image"] == config["services"]["vlm"]["image"]
    assert vo["command"] == ["python", "-m", "services.vlm"]
    env = vo["environment"]
    assert env["BREATHVL_SEMANTIC_BACKEND"] == "openai"
    assert env["BREATHVL_VLM_BASE_URL"] == "http://vllm:8000/v1"
    assert env["BREATHVL_VLM_MODEL"] == _option(cmd, "--served-model-name")
    assert "BREATHVL_VLM_API_KEY" not in env
    assert vo["depends_on"]["vllm"]["condition"] == "service_healthy"
    assert vo["healthcheck"]["test"] == ["CMD", "python", "-m", "services.common.healthcheck",
                                         "50054"]
    assert set(vo["networks"]) == {"internal"} and "ports" not in vo
    # without the profile none of it starts
    assert "profiles" not in config["services"]["vlm"]


def test_the_gateway_is_pointed_at_the_openai_vlm_by_one_variable() -> None:
    yaml = pytest.importorskip("yaml")
    exe = shutil.which("docker-compose")
    if exe is None:
        pytest.skip("docker-compose is not installed")
    env = {k: v for k, v in os.environ.items() if not k.startswith("BREATHVL_")}
    env.update(BREATHVL_VLM_HOST="vlm-openai", BREATHVL_VLM_MODEL="internvl-brea",
               BREATHVL_VLM_MODEL_DIR="/srv/models/brea-vl-2025")
    res = subprocess.run([exe, "-f", "docker-compose.yml", "--profile", "vlm-gpu", "config"],
                         cwd=REPO, env=env, capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    svc = yaml.safe_load(res.stdout)["services"]
    assert svc["gateway"]["environment"]["BREATHVL_VLM_TARGET"] == "vlm-openai:50054"
    cmd = [str(c) for c in svc["vllm"]["command"]]
    assert _option(cmd, "--served-model-name") == "internvl-brea"
    assert svc["vlm-openai"]["environment"]["BREATHVL_VLM_MODEL"] == "internvl-brea"
    assert ("/srv/models/brea-vl-2025", "/models/brea-vl", True) in _mounts(svc["vllm"])


def test_vlm_cpu_profile_serves_the_shipped_model_with_breathvl_vlm_serve(
        config: dict[str, Any]) -> None:
    from breathvl.vlm.card import NAME, VERSION

    engine = config["services"]["vlm-engine"]
    assert engine["profiles"] == ["vlm-cpu"]
    assert engine["image"] == "breathvl-vlm:0.1.0" and engine["build"]["args"]["VLM"] == "1"
    cmd = [str(c) for c in engine["command"]]
    assert cmd[:3] == ["breathvl", "vlm", "serve"]
    assert _option(cmd, "--port") == "8000" and _option(cmd, "--host") == "0.0.0.0"
    assert "deploy" not in engine  # CPU: no device reservation
    assert engine["environment"]["HF_HUB_OFFLINE"] == "1"
    assert "/health" in " ".join(engine["healthcheck"]["test"])
    assert set(engine["networks"]) == {"internal"} and "ports" not in engine
    served = config["services"]["vlm-served"]
    assert served["profiles"] == ["vlm-cpu"]
    assert served["image"] == config["services"]["vlm"]["image"]  # the vlm service needs no torch
    assert served["command"] == ["python", "-m", "services.vlm"]
    env = served["environment"]
    assert env["BREATHVL_SEMANTIC_BACKEND"] == "openai"
    assert env["BREATHVL_VLM_BASE_URL"] == "http://vlm-engine:8000/v1"
    assert env["BREATHVL_VLM_MODEL"] == f"{NAME}-{VERSION}"  # serve's model id of the card
    assert served["depends_on"]["vlm-engine"]["condition"] == "service_healthy"
    assert set(served["networks"]) == {"internal"} and "ports" not in served
