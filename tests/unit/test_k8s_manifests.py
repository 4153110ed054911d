"""deploy/k8s: every overlay renders with `kubectl kustomize`, every object validates
offline against the Kubernetes 1.30 schemas (kubernetes-validate, strict: unknown
fields are errors), and the rendered stack has what docs/kubernetes.md promises:
compose's image, commands and health-check ports; gRPC probes; resources; non-root
pods; the gateway's drain; Redis with AOF and a password from a Secret; placeholder
secrets that no gateway accepts, replaced by a site overlay; NetworkPolicies that let
only the gateway in and only the gateway reach the internal services; HPAs and PDBs;
headless Services the gateway reaches through `dns:///`; pinned images; a ConfigMap
that covers docs/configuration.md. docker-compose.yml still validates.

Needs `kubectl` (skipped without it) and no cluster."""

from __future__ import annotations

import base64
import os
import re
import shutil
import subprocess
import tomllib
from pathlib import Path
from typing import Any

import pytest

from services.common.auth import MIN_TOKEN_LENGTH

yaml = pytest.importorskip("yaml")

REPO = Path(__file__).resolve().parents[2]
K8S = REPO / "deploy" / "k8s"
OVERLAYS = ("cpu", "cpu-vlm", "gpu-vllm")
KUBERNETES_VERSION = "1.30"
"""The schemas every object is validated against: the oldest minor version still
supported by the major distributions when this was written (grpc probes are GA since
1.27, policy/v1 and autoscaling/v2 since 1.21 and 1.23)."""
NAMESPACE = "breathvl"
SERVICES = ("gateway", "perception", "registration", "vlm", "worker")
GRPC_PORTS = {"gateway": 50051, "perception": 50052, "registration": 50053, "vlm": 50054}
REDIS_CLIENTS = {"gateway", "registration", "vlm", "worker"}
"""The processes that open Redis (perception never does)."""

Obj = dict[str, Any]


def kustomize(folder: Path) -> list[Obj]:
    kubectl = shutil.which("kubectl")
    if kubectl is None:
        pytest.skip("kubectl is not installed: the Kubernetes manifests are not rendered "
                    "nor validated (install kubectl, which includes kustomize)")
    res = subprocess.run([kubectl, "kustomize", str(folder)], capture_output=True,
                         text=True, timeout=60)
    assert res.returncode == 0, f"kubectl kustomize {folder} failed:\n{res.stderr}"
    return [d for d in yaml.safe_load_all(res.stdout) if d]


@pytest.fixture(scope="module")
def rendered() -> dict[str, list[Obj]]:
    return {name: kustomize(K8S / "overlays" / name) for name in OVERLAYS}


@pytest.fixture(scope="module", params=OVERLAYS)
def objs(request: pytest.FixtureRequest, rendered: dict[str, list[Obj]]) -> list[Obj]:
    return rendered[request.param]


@pytest.fixture(scope="module")
def site(tmp_path_factory: pytest.TempPathFactory) -> tuple[list[Obj], str, str]:
    """The documented procedure on a copy of deploy/k8s: site.example copied to site/,
    the two secret files written, rendered. (objects, token, password)."""
    root = tmp_path_factory.mktemp("k8s") / "k8s"
    shutil.copytree(K8S, root, ignore=shutil.ignore_patterns("site"))
    shutil.copytree(root / "site.example", root / "site")
    (root / "site" / "secrets").mkdir(exist_ok=True)
    token, password = "t0k3n-" + "a" * 40, "pa/ss:w@rd-" + "b" * 30
    (root / "site" / "secrets" / "api-token").write_text(token + "\n")
    (root / "site" / "secrets" / "redis-password").write_text(password + "\n")
    return kustomize(root / "site"), token, password


def of_kind(objs: list[Obj], kind: str) -> dict[str, Obj]:
    return {o["metadata"]["name"]: o for o in objs if o["kind"] == kind}


def workloads(objs: list[Obj]) -> dict[str, Obj]:
    return {**of_kind(objs, "Deployment"), **of_kind(objs, "StatefulSet")}


def container(workload: Obj) -> Obj:
    containers = workload["spec"]["template"]["spec"]["containers"]
    assert len(containers) == 1, workload["metadata"]["name"]
    return dict(containers[0])


def env_of(c: Obj) -> dict[str, str]:
    return {e["name"]: e["value"] for e in c.get("env", []) if "value" in e}


def config_of(objs: list[Obj]) -> dict[str, str]:
    (cm,) = [o for o in objs if o["kind"] == "ConfigMap"
             and o["metadata"]["name"].startswith("breathvl-config")]
    return dict(cm["data"])


def compose() -> Obj:
    return dict(yaml.safe_load((REPO / "docker-compose.yml").read_text()))


def compose_default(value: str) -> str:
    """``${VAR:-default}`` -> default."""
    return re.sub(r"\$\{[A-Z_]+:-([^}]*)\}", r"\1", value)


# -- rendering and schemas ----------------------------------------------------------

def test_the_overlays_are_cpu_cpu_vlm_and_gpu_vllm() -> None:
    assert sorted(p.name for p in (K8S / "overlays").iterdir() if p.is_dir()) == sorted(OVERLAYS)


def test_every_object_validates_against_the_kubernetes_schemas(objs: list[Obj]) -> None:
    kv = pytest.importorskip(
        "kubernetes_validate", reason="kubernetes-validate (the dev extra) is not "
        "installed in this environment: run make setup")
    problems = []
    for o in objs:
        try:
            kv.validate(o, KUBERNETES_VERSION, strict=True)
        except kv.ValidationError as e:
            problems.append(f"{o['kind']}/{o['metadata']['name']}: "
                            f"{'.'.join(map(str, e.path))}: {e.message}")
        except kv.SchemaNotFoundError as e:
            problems.append(e.message)
    assert not problems, "\n".join(problems)


def test_every_object_is_in_the_namespace_and_labelled_part_of_the_stack(
        objs: list[Obj]) -> None:
    for o in objs:
        assert o["metadata"].get("namespace") == NAMESPACE, o["metadata"]["name"]
        assert o["metadata"]["labels"]["app.kubernetes.io/part-of"] == "breathvl"
    assert not of_kind(objs, "Namespace"), "kubectl delete -k must not delete the namespace"


# -- the workloads ----------------------------------------------------------------

def test_every_service_runs_compose_s_command_from_compose_s_image(objs: list[Obj]) -> None:
    svc = compose()["services"]
    deployments = of_kind(objs, "Deployment")
    for name in SERVICES:
        c = container(deployments[name])
        assert c["command"] == svc[name]["command"] == ["python", "-m", f"services.{name}"]
        assert c["image"] == svc[name]["image"] == "breathvl:0.1.0"
        refs = [e["configMapRef"]["name"] for e in c["envFrom"]]
        assert refs == [n for n in of_kind(objs, "ConfigMap") if n.startswith("breathvl-config")]


def test_grpc_services_have_grpc_health_probes_on_compose_s_health_check_ports(
        objs: list[Obj]) -> None:
    svc = compose()["services"]
    deployments = of_kind(objs, "Deployment")
    for name, port in GRPC_PORTS.items():
        # compose: python -m services.common.healthcheck PORT
        assert svc[name]["healthcheck"]["test"][-1] == str(port)
        c = container(deployments[name])
        for probe in ("startupProbe", "readinessProbe", "livenessProbe"):
            assert c[probe]["grpc"] == {"port": port}, (name, probe)
        assert {p["name"]: p["containerPort"] for p in c["ports"]}["grpc"] == port
        env = {**config_of(objs), **env_of(c)}
        assert env["BREATHVL_GRPC_PORT" if name == "gateway"
                   else f"BREATHVL_{name.upper()}_PORT"] == str(port)
        assert env["BREATHVL_BIND"] == "0.0.0.0"


def test_the_worker_is_probed_as_compose_probes_it(objs: list[Obj]) -> None:
    """The worker has no port: compose's `--rq-worker` probe, for both."""
    test = compose()["services"]["worker"]["healthcheck"]["test"]
    c = container(of_kind(objs, "Deployment")["worker"])
    for probe in ("readinessProbe", "livenessProbe"):
        assert c[probe]["exec"]["command"] == test[1:], probe
        assert c[probe]["exec"]["command"][-1] == "--rq-worker"


def _cpu(q: str | int) -> float:
    s = str(q)
    return float(s[:-1]) / 1000 if s.endswith("m") else float(s)


def _bytes(q: str | int) -> float:
    s = str(q)
    for suffix, factor in (("Ki", 2**10), ("Mi", 2**20), ("Gi", 2**30), ("Ti", 2**40)):
        if s.endswith(suffix):
            return float(s[:-2]) * factor
    return float(s)


def test_every_container_has_requests_within_limits(objs: list[Obj]) -> None:
    for name, w in workloads(objs).items():
        res = container(w)["resources"]
        for key, parse in (("cpu", _cpu), ("memory", _bytes)):
            assert key in res["requests"] and key in res["limits"], (name, key)
            assert 0 < parse(res["requests"][key]) <= parse(res["limits"][key]), (name, key)


def test_every_pod_runs_non_root_under_the_restricted_pod_security_profile(
        objs: list[Obj]) -> None:
    """What Pod Security Admission's `restricted` level asks, and a read-only root
    with an emptyDir where the process writes (/tmp: temporary map folders,
    matplotlib's config)."""
    for name, w in workloads(objs).items():
        pod = w["spec"]["template"]["spec"]
        assert pod["securityContext"]["runAsNonRoot"] is True, name
        assert pod["securityContext"]["runAsUser"] != 0, name
        assert pod["securityContext"]["seccompProfile"] == {"type": "RuntimeDefault"}, name
        assert pod["automountServiceAccountToken"] is False, name
        assert pod["enableServiceLinks"] is False, name
        sc = container(w)["securityContext"]
        assert sc["allowPrivilegeEscalation"] is False, name
        assert sc["capabilities"] == {"drop": ["ALL"]}, name
        assert sc["readOnlyRootFilesystem"] is True, name
        assert "hostPath" not in str(pod["volumes"]), name
        if name in SERVICES:
            assert pod["securityContext"]["runAsUser"] == 10001  # deploy/Dockerfile's user
            volumes = {v["name"]: v for v in pod["volumes"]}
            mounts = {m["mountPath"]: m["name"] for m in container(w)["volumeMounts"]}
            assert "emptyDir" in volumes[mounts["/tmp"]], name


def test_the_gateway_drains_before_sigterm_within_its_grace_period(objs: list[Obj]) -> None:
    gw = of_kind(objs, "Deployment")["gateway"]
    pod = gw["spec"]["template"]["spec"]
    command = container(gw)["lifecycle"]["preStop"]["exec"]["command"]
    assert command[0] == "sleep"
    drain = int(command[1])
    assert drain >= 20, "clients need time to finish or to resume elsewhere"
    # after the drain: uvicorn's shutdown and the gRPC server's 2 s of grace
    assert pod["terminationGracePeriodSeconds"] >= drain + 10
    assert gw["spec"]["strategy"]["rollingUpdate"]["maxUnavailable"] == 0


def _mounted_secret(w: Obj, path: str) -> tuple[str, str]:
    """(secret name, key) of the file ``path`` inside ``w``'s container."""
    pod = w["spec"]["template"]["spec"]
    volumes = {v["name"]: v for v in pod["volumes"]}
    for m in container(w)["volumeMounts"]:
        folder = m["mountPath"].rstrip("/") + "/"
        if not path.startswith(folder):
            continue
        rest = path[len(folder):]
        v = volumes[m["name"]]
        sources = ([s["secret"] for s in v["projected"]["sources"]] if "projected" in v
                   else [v["secret"]])
        for s in sources:
            for item in s["items"]:
                if item["path"] == rest:
                    return s.get("name") or s["secretName"], item["key"]
    raise AssertionError(f"{w['metadata']['name']}: nothing mounted at {path}")


def _generated(objs: list[Obj], kind: str, prefix: str) -> str:
    (name,) = [n for n in of_kind(objs, kind) if re.fullmatch(rf"{prefix}-[a-z0-9]{{10}}", n)]
    return name


def test_redis_is_a_statefulset_with_aof_on_a_claim_and_a_password_from_the_secret(
        objs: list[Obj]) -> None:
    redis = of_kind(objs, "StatefulSet")["redis"]
    assert redis["spec"]["replicas"] == 1
    c = container(redis)
    script = " ".join(c["command"])
    for flag in ("--appendonly yes", "--appendfsync everysec", "--protected-mode yes",
                 '--requirepass "$pw"', "--dir /data"):
        assert flag in script
    assert '[ -n "$pw" ]' in script, "an empty password must stop Redis"
    assert "cat /run/secrets/redis_password" in script
    secret = _generated(objs, "Secret", "breathvl-redis-password")
    assert _mounted_secret(redis, "/run/secrets/redis_password") == (secret, "password")
    (claim,) = redis["spec"]["volumeClaimTemplates"]
    assert {m["name"]: m["mountPath"] for m in c["volumeMounts"]}[claim["metadata"]["name"]] \
        == "/data"
    assert "REDISCLI_AUTH" in " ".join(c["readinessProbe"]["exec"]["command"])


def test_redis_clients_read_the_password_file_and_the_gateway_the_token_file(
        objs: list[Obj]) -> None:
    """As compose: BREATHVL_REDIS_PASSWORD_FILE names a file of the Secret (the
    environment never holds the password), BREATHVL_API_TOKEN_FILE the token's."""
    deployments = of_kind(objs, "Deployment")
    redis_secret = _generated(objs, "Secret", "breathvl-redis-password")
    for name in SERVICES:
        env = env_of(container(deployments[name]))
        if name in REDIS_CLIENTS:
            assert _mounted_secret(deployments[name], env["BREATHVL_REDIS_PASSWORD_FILE"]) \
                == (redis_secret, "password")
        else:
            assert "BREATHVL_REDIS_PASSWORD_FILE" not in env, name
        assert "BREATHVL_API_TOKEN" not in env and "BREATHVL_REDIS_PASSWORD" not in env
    env = env_of(container(deployments["gateway"]))
    assert _mounted_secret(deployments["gateway"], env["BREATHVL_API_TOKEN_FILE"]) \
        == (_generated(objs, "Secret", "breathvl-api-token"), "api-token")
    config = config_of(objs)
    assert not any("TOKEN" in k or "PASSWORD" in k or "API_KEY" in k for k in config)


def _secret_values(objs: list[Obj]) -> dict[str, str]:
    return {name.rsplit("-", 1)[0]: base64.b64decode(value).decode()
            for name, s in of_kind(objs, "Secret").items()
            for value in s["data"].values()}


def test_the_committed_secrets_are_empty_placeholders_nothing_accepts(objs: list[Obj]) -> None:
    values = _secret_values(objs)
    assert set(values) == {"breathvl-api-token", "breathvl-redis-password"}
    # the gateway refuses a token shorter than MIN_TOKEN_LENGTH; Redis and the
    # services refuse an empty password
    assert len(values["breathvl-api-token"].strip()) < MIN_TOKEN_LENGTH
    assert values["breathvl-redis-password"].strip() == ""
    for f in (K8S / "base" / "secrets").glob("*.placeholder"):
        assert f.read_text().strip() == "", f


def test_the_site_overlay_replaces_the_placeholders_with_hospital_it_s_files(
        site: tuple[list[Obj], str, str], rendered: dict[str, list[Obj]]) -> None:
    objs, token, password = site
    assert _secret_values(objs) == {"breathvl-api-token": token + "\n",
                                    "breathvl-redis-password": password + "\n"}
    # new content, new name: every pod that mounts a secret rolls
    new = {n.rsplit("-", 1)[0]: n for n in of_kind(objs, "Secret")}
    old = {n.rsplit("-", 1)[0]: n for n in of_kind(rendered["cpu"], "Secret")}
    assert set(new.values()).isdisjoint(old.values())
    gateway = of_kind(objs, "Deployment")["gateway"]
    assert _mounted_secret(gateway, "/run/secrets/api_token")[0] == new["breathvl-api-token"]
    for w in workloads(objs).values():
        assert not set(old.values()) & set(re.findall(r"breathvl-[a-z-]+-[a-z0-9]{10}", str(w)))
    assert container(gateway)["image"] == "registry.hospital.example/breathvl:0.1.0"
    assert {o["metadata"]["namespace"] for o in objs} == {NAMESPACE}


def test_no_real_secret_is_committed_under_deploy_k8s() -> None:
    assert "/site/" in (K8S / ".gitignore").read_text().split()
    assert not list((K8S / "site.example").rglob("api-token*"))
    assert not list((K8S / "site.example").rglob("redis-password*"))


# -- the network ----------------------------------------------------------------------

def _name(selector: Obj) -> str:
    return str(selector["matchLabels"]["app.kubernetes.io/name"])


def _edges(objs: list[Obj]) -> tuple[set[tuple[str, str, int]], set[tuple[str, str, int]],
                                     dict[str, set[int]], set[tuple[str, int]]]:
    """(pod -> pod ingress edges, pod -> pod egress edges, ports each pod admits from
    anywhere, (pod, port) egress beyond the namespace's pods)."""
    ingress: set[tuple[str, str, int]] = set()
    egress: set[tuple[str, str, int]] = set()
    anywhere: dict[str, set[int]] = {}
    outside: set[tuple[str, int]] = set()
    for p in of_kind(objs, "NetworkPolicy").values():
        spec = p["spec"]
        target = _name(spec["podSelector"]) if spec["podSelector"] else "*"
        for rule in spec.get("ingress") or []:
            ports = {int(x["port"]) for x in rule["ports"]}
            if "from" not in rule:
                anywhere.setdefault(target, set()).update(ports)
            for peer in rule.get("from", []):
                if set(peer) == {"podSelector"}:
                    ingress |= {(_name(peer["podSelector"]), target, q) for q in ports}
                else:  # a namespace (Prometheus) or an address block
                    assert ports == {9100}, (p["metadata"]["name"], peer)
        for rule in spec.get("egress") or []:
            ports = {int(x["port"]) for x in rule["ports"]}
            for peer in rule["to"]:
                if set(peer) == {"podSelector"}:
                    egress |= {(target, _name(peer["podSelector"]), q) for q in ports}
                else:
                    outside |= {(target, q) for q in ports}
    return ingress, egress, anywhere, outside


def test_network_policies_deny_all_but_the_stack_s_own_paths(
        rendered: dict[str, list[Obj]]) -> None:
    for overlay, objs in rendered.items():
        policies = of_kind(objs, "NetworkPolicy")
        deny = policies["default-deny-all"]["spec"]
        assert deny == {"podSelector": {}, "policyTypes": ["Ingress", "Egress"]}
        expected = {("gateway", "perception", 50052), ("gateway", "registration", 50053),
                    ("gateway", "vlm", 50054), *((c, "redis", 6379) for c in REDIS_CLIENTS)}
        if overlay in ("gpu-vllm", "cpu-vlm"):
            expected.add(("vlm", "model-server", 8000))
        ingress, egress, anywhere, outside = _edges(objs)
        assert ingress == expected, overlay
        assert egress == expected, overlay
        # only the gateway is reachable from outside, on its gRPC and REST ports
        assert anywhere == {"gateway": {50051, 8080}}, overlay
        # beyond the pods: DNS only (every pod, port 53)
        assert outside == {("*", 53)}, overlay
        # every pod is covered by a policy naming it (not just the default deny)
        named = {_name(p["spec"]["podSelector"]) for p in policies.values()
                 if p["spec"]["podSelector"]}
        labels = {w["spec"]["template"]["metadata"]["labels"]["app.kubernetes.io/name"]
                  for w in workloads(objs).values()}
        assert labels <= named, overlay


# -- scaling and disruption -------------------------------------------------------

def test_hpas_scale_registration_and_perception_on_cpu(objs: list[Obj]) -> None:
    hpas = of_kind(objs, "HorizontalPodAutoscaler")
    assert set(hpas) == {"perception", "registration"}
    deployments = of_kind(objs, "Deployment")
    for name, h in hpas.items():
        assert h["apiVersion"] == "autoscaling/v2"
        assert h["spec"]["scaleTargetRef"] == {"apiVersion": "apps/v1", "kind": "Deployment",
                                               "name": name}
        (metric,) = h["spec"]["metrics"]
        assert metric["resource"]["name"] == "cpu"
        assert metric["resource"]["target"]["type"] == "Utilization"
        assert 2 <= h["spec"]["minReplicas"] < h["spec"]["maxReplicas"]
        # the HPA owns the replica count: an apply must not reset it
        assert "replicas" not in deployments[name]["spec"]


def test_every_deployment_with_more_than_one_replica_has_a_pdb_that_allows_a_drain(
        objs: list[Obj]) -> None:
    hpa_min = {h["spec"]["scaleTargetRef"]["name"]: h["spec"]["minReplicas"]
               for h in of_kind(objs, "HorizontalPodAutoscaler").values()}
    pdbs = of_kind(objs, "PodDisruptionBudget")
    replicated = set()
    for name, d in of_kind(objs, "Deployment").items():
        replicas = hpa_min.get(name, d["spec"].get("replicas", 1))
        if replicas < 2:
            continue
        replicated.add(name)
        labels = d["spec"]["template"]["metadata"]["labels"]
        (pdb,) = [p for p in pdbs.values() if p["spec"]["selector"]["matchLabels"].items()
                  <= labels.items()]
        assert 1 <= pdb["spec"]["minAvailable"] < replicas, name
    assert {"gateway", "perception", "registration", "vlm"} <= replicated


# -- reaching the services ---------------------------------------------------------

def test_the_gateway_is_a_load_balancer_for_grpc_and_rest(objs: list[Obj]) -> None:
    svc = of_kind(objs, "Service")["gateway"]
    assert svc["spec"]["type"] == "LoadBalancer"
    ports = {p["port"]: p["targetPort"] for p in svc["spec"]["ports"]}
    assert ports == {50051: "grpc", 8080: "http"}
    c = container(of_kind(objs, "Deployment")["gateway"])
    assert {p["name"]: p["containerPort"] for p in c["ports"]} == {"grpc": 50051, "http": 8080}
    assert svc["spec"]["loadBalancerSourceRanges"]


def test_the_gateway_balances_over_headless_services_through_dns(objs: list[Obj]) -> None:
    services = of_kind(objs, "Service")
    config = config_of(objs)
    for name in ("perception", "registration", "vlm"):
        spec = services[name]["spec"]
        assert spec["clusterIP"] == "None", name
        assert spec["selector"] == {"app.kubernetes.io/name": name}
        assert config[f"BREATHVL_{name.upper()}_TARGET"] == \
            f"dns:///{name}.{NAMESPACE}.svc.cluster.local:{GRPC_PORTS[name]}"
    assert services["redis"]["spec"]["ports"][0]["port"] == 6379
    assert config["BREATHVL_REDIS_URL"] == f"redis://redis.{NAMESPACE}.svc.cluster.local:6379/0"


def test_every_image_is_pinned_to_a_release(objs: list[Obj]) -> None:
    version = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["version"]
    for name, w in workloads(objs).items():
        image = container(w)["image"]
        assert re.fullmatch(r"[a-z0-9./-]+:v?\d+\.\d+\.\d+(@sha256:[0-9a-f]{64})?", image), \
            f"{name}: {image} is not pinned to a release"
        if name in SERVICES:
            assert image == f"breathvl:{version}"


def test_the_config_map_covers_every_setting_of_configuration_md() -> None:
    """Every service variable of docs/configuration.md's table is in base/config.env
    (set, or commented with its default), and every variable set there is a
    documented one (a misspelt name would be ignored silently by the services)."""
    documented = set()
    for line in (REPO / "docs" / "configuration.md").read_text().splitlines():
        cells = [c.strip() for c in line.split("|")]
        if len(cells) < 4 or not cells[1].startswith("`BREATHVL_"):
            continue
        if cells[2] in ("`make up`", "client"):
            continue
        documented |= set(re.findall(r"`(BREATHVL_[A-Z0-9_]+)`", cells[1]))
    assert len(documented) > 40
    text = (K8S / "base" / "config.env").read_text()
    mentioned = set(re.findall(r"\b(BREATHVL_[A-Z0-9_]+)\b", text))
    assert not documented - mentioned, f"missing from config.env: {documented - mentioned}"
    set_here = set(re.findall(r"^(BREATHVL_[A-Z0-9_]+)=", text, re.M))
    assert set_here <= documented, f"not documented: {set_here - documented}"


def test_the_gpu_overlay_serves_brea_vl_with_compose_s_vllm_on_a_gpu(
        rendered: dict[str, list[Obj]]) -> None:
    objs = rendered["gpu-vllm"]
    vllm = compose()["services"]["vllm"]
    server = of_kind(objs, "Deployment")["model-server"]
    c = container(server)
    assert c["image"] == compose_default(vllm["image"])  # one pin, as compose
    assert c["command"] == vllm["entrypoint"] == ["vllm", "serve"]
    args = [compose_default(str(a)) for a in vllm["command"]]
    i = args.index("--gpu-memory-utilization")
    assert c["args"][:i] == args[:i]  # the GPU is the pod's alone: its own fraction
    assert c["args"][i] == "--gpu-memory-utilization" and 0 < float(c["args"][i + 1]) <= 0.95
    assert env_of(c)["HF_HUB_OFFLINE"] == "1"
    assert c["resources"]["limits"]["nvidia.com/gpu"] == 1
    pod = server["spec"]["template"]["spec"]
    assert pod["nodeSelector"] and pod["tolerations"]
    mounts = {m["mountPath"]: m for m in c["volumeMounts"]}
    assert mounts["/models/brea-vl"]["readOnly"] is True
    config = config_of(objs)
    assert config["BREATHVL_SEMANTIC_BACKEND"] == "openai"
    port = of_kind(objs, "Service")["model-server"]["spec"]["ports"][0]["port"]
    assert config["BREATHVL_VLM_BASE_URL"] == \
        f"http://model-server.{NAMESPACE}.svc.cluster.local:{port}/v1"
    assert config["BREATHVL_VLM_MODEL"] == c["args"][c["args"].index("--served-model-name") + 1]
    assert config_of(rendered["cpu"])["BREATHVL_SEMANTIC_BACKEND"] == "atlas"
    assert "model-server" not in of_kind(rendered["cpu"], "Deployment")


def test_the_cpu_vlm_overlay_serves_the_shipped_vlm_with_compose_s_engine_on_cpu(
        rendered: dict[str, list[Obj]]) -> None:
    objs = rendered["cpu-vlm"]
    engine = compose()["services"]["vlm-engine"]
    server = of_kind(objs, "Deployment")["model-server"]
    c = container(server)
    assert c["image"] == engine["image"] == "breathvl-vlm:0.1.0"  # one pin, as compose
    cmd = [compose_default(str(a)) for a in engine["command"]]
    assert c["command"] + c["args"] == cmd  # breathvl vlm serve --host 0.0.0.0 --port 8000
    assert env_of(c)["HF_HUB_OFFLINE"] == "1"
    assert "nvidia.com/gpu" not in c["resources"]["limits"]
    pod = server["spec"]["template"]["spec"]
    assert "nodeSelector" not in pod and "tolerations" not in pod
    for probe in ("startupProbe", "readinessProbe", "livenessProbe"):
        assert c[probe]["httpGet"] == {"path": "/health", "port": "http"}, probe
    mounts = {m["mountPath"]: m["name"] for m in c["volumeMounts"]}
    assert "emptyDir" in {v["name"]: v for v in pod["volumes"]}[mounts["/tmp"]]
    config = config_of(objs)
    assert config["BREATHVL_SEMANTIC_BACKEND"] == "openai"
    port = of_kind(objs, "Service")["model-server"]["spec"]["ports"][0]["port"]
    assert config["BREATHVL_VLM_BASE_URL"] == \
        f"http://model-server.{NAMESPACE}.svc.cluster.local:{port}/v1"
    served = compose()["services"]["vlm-served"]["environment"]["BREATHVL_VLM_MODEL"]
    assert config["BREATHVL_VLM_MODEL"] == compose_default(served)


def test_compose_file_still_validates() -> None:
    exe = shutil.which("docker-compose")
    if exe is None:
        pytest.skip("docker-compose is not installed: the compose file is not validated")
    env = {k: v for k, v in os.environ.items() if not k.startswith("BREATHVL_")}
    res = subprocess.run([exe, "-f", "docker-compose.yml", "config", "-q"], cwd=REPO,
                         env=env, capture_output=True, text=True, timeout=60)
    assert res.returncode == 0, res.stderr
