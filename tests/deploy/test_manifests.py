"""Static checks of the deployment files: docker-compose.yml, deployments/compose.*.yml, the Kubernetes
manifests (deployments/k8s/, deployments/k8s-overlays/) and the Dockerfiles.

No image is built and no container or cluster is started. What runs: the Compose Specification schema
(check-jsonschema's vendored copy), the Kubernetes OpenAPI schemas (kubernetes-validate, bundled,
strict), `kubectl kustomize` where kubectl is installed, hadolint, and assertions on what would break a
deployment: probes, replica and rollout rules, Secret placeholders, names that must match (HPA target,
Secret keys, settings fields). The Redis ACL lines of both the manifests and the compose override are
run on a real local redis-server, and the agent's heartbeat healthcheck is run against it.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import shutil
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import yaml

REPO = Path(__file__).resolve().parents[2]
DEPLOY = REPO / "deployments"
K8S = DEPLOY / "k8s"
GPU_OVERLAY = DEPLOY / "k8s-overlays" / "gpu"
COMPOSE = REPO / "docker-compose.yml"
COMPOSE_OVERRIDES = [DEPLOY / "compose.gpu.yml", DEPLOY / "compose.redis-acl.yml"]
DOCKERFILES = [DEPLOY / "server.Dockerfile", DEPLOY / "server-gpu.Dockerfile", DEPLOY / "agent.Dockerfile"]
BIN = Path(sys.executable).parent
K8S_VERSIONS = ["1.37.0", "1.29.0"]  # the newest bundled schemas, and an older cluster still in use

SERVER_DEPLOYMENT = "uspilot-server"
AGENT_LABEL = "uspilot-agent"
#: Settings the server gains in issue 7 (auth, CORS, log format, Redis ACL user). Checked on their own so
#: that, while server/settings.py does not have them yet, only that check is skipped, with this list.
PENDING_SERVER_ENV = {"USPILOT_AUTH__TOKENS", "USPILOT_CORS_ORIGINS", "USPILOT_LOG_FORMAT",
                      "USPILOT_REDIS_USERNAME", "USPILOT_REDIS_PASSWORD"}
PLACEHOLDER = "REPLACE_ME"


# --------------------------------------------------------------------------------------------- helpers


def _tool(name: str) -> str:
    path = BIN / name
    if not path.exists():
        found = shutil.which(name)
        if found is None:
            pytest.fail(f"{name} is not installed next to {sys.executable}: pip install -e '.[dev]'", pytrace=False)
        return found
    return str(path)


def _run(cmd: list[str], **kw: Any) -> subprocess.CompletedProcess[str]:
    return subprocess.run(cmd, capture_output=True, text=True, check=False, timeout=120, **kw)


def _load_all(path: Path) -> list[dict]:
    return [d for d in yaml.safe_load_all(path.read_text()) if d]


def _compose(path: Path = COMPOSE) -> dict:
    return yaml.safe_load(path.read_text())


def _manifest_files() -> list[Path]:
    return sorted(p for p in K8S.glob("*.yaml") if p.name != "kustomization.yaml")


def _kustomization(folder: Path) -> dict:
    return yaml.safe_load((folder / "kustomization.yaml").read_text())


@pytest.fixture(scope="module")
def kubectl() -> str | None:
    return shutil.which("kubectl")


def _render(kubectl: str, folder: Path) -> list[dict]:
    proc = _run([kubectl, "kustomize", str(folder)])
    assert proc.returncode == 0, f"kubectl kustomize {folder} failed:\n{proc.stderr}"
    return [d for d in yaml.safe_load_all(proc.stdout) if d]


@pytest.fixture(scope="module")
def base_objects(kubectl: str | None) -> list[dict]:
    """The base as kubectl renders it, or (without kubectl) the listed files as they are, namespaced."""
    if kubectl:
        return _render(kubectl, K8S)
    objects = []
    for name in _kustomization(K8S)["resources"]:
        for obj in _load_all(K8S / name):
            if obj["kind"] != "Namespace":
                obj.setdefault("metadata", {}).setdefault("namespace", _kustomization(K8S)["namespace"])
            objects.append(obj)
    return objects


@pytest.fixture(scope="module")
def gpu_objects(kubectl: str | None) -> list[dict]:
    if not kubectl:
        pytest.skip("kubectl is not installed: the GPU overlay's patches are not rendered (the base files "
                    "are still checked one by one)")
    return _render(kubectl, GPU_OVERLAY)


def _one(objects: list[dict], kind: str, name: str) -> dict:
    found = [o for o in objects if o["kind"] == kind and o["metadata"]["name"] == name]
    assert len(found) == 1, f"expected one {kind}/{name}, found {len(found)}"
    return found[0]


def _containers(pod_spec: dict) -> list[dict]:
    return list(pod_spec.get("initContainers", [])) + list(pod_spec["containers"])


def _workloads(objects: list[dict]) -> list[dict]:
    return [o for o in objects if o["kind"] in {"Deployment", "StatefulSet", "DaemonSet", "Job"}]


def _agents(objects: list[dict]) -> list[dict]:
    return [o for o in objects if o["kind"] == "Deployment"
            and o["spec"]["template"]["metadata"]["labels"].get("app.kubernetes.io/name") == AGENT_LABEL]


def _env(container: dict) -> dict[str, dict]:
    return {e["name"]: e for e in container.get("env", [])}


def _secret_values(objects: list[dict]) -> dict[tuple[str, str], str]:
    values: dict[tuple[str, str], str] = {}
    for s in (o for o in objects if o["kind"] == "Secret"):
        for key, value in (s.get("stringData") or {}).items():
            values[(s["metadata"]["name"], key)] = str(value)
    return values


_VAR = re.compile(r"\$\(([A-Za-z_][A-Za-z0-9_]*)\)")


def _expand_k8s_env(container: dict, objects: list[dict], secrets: dict[tuple[str, str], str]) -> dict[str, str]:
    """The environment Kubernetes would give this container: envFrom ConfigMaps, then env in order, with
    secretKeyRef values from ``secrets`` and $(VAR) expanded from variables defined before."""
    env: dict[str, str] = {}
    for src in container.get("envFrom", []):
        env.update(_one(objects, "ConfigMap", src["configMapRef"]["name"])["data"])
    for item in container.get("env", []):
        if "value" in item:
            env[item["name"]] = _VAR.sub(lambda m: env.get(m.group(1), m.group(0)), item["value"])
        else:
            ref = item["valueFrom"]["secretKeyRef"]
            env[item["name"]] = secrets[(ref["name"], ref["key"])]
    return env


_INTERP = re.compile(r"\$\{([A-Za-z_][A-Za-z0-9_]*)(?:(:?[-?])([^}]*))?\}")


def _interpolate(text: str, values: dict[str, str]) -> str:
    """Compose's ${VAR}, ${VAR:-default} and ${VAR:?error} interpolation (enough for these files)."""

    def sub(m: re.Match[str]) -> str:
        name, op, arg = m.group(1), m.group(2), m.group(3)
        if name in values and (values[name] or not (op or "").startswith(":")):
            return values[name]
        if op and op.endswith("?"):
            raise KeyError(f"${{{name}}} is required: {arg}")
        return arg if op else ""

    return _INTERP.sub(sub, text)


def _compose_env(path: Path, service: str) -> dict[str, str]:
    env = (_compose(path)["services"].get(service) or {}).get("environment") or {}
    assert isinstance(env, dict), f"{path.name}: {service}.environment should be a mapping"
    return {k: str(v) for k, v in env.items()}


#: Stand-ins for the values a deployer provides (never real: the token is a fixed test string).
EXAMPLE_TOKEN_HASH = hashlib.sha256(b"example-token-for-tests").hexdigest()
EXAMPLE_VALUES = {
    "USPILOT_AUTH__TOKENS": json.dumps([{"name": "demo", "role": "operator", "sha256": EXAMPLE_TOKEN_HASH}]),
    "REDIS_SERVER_PASSWORD": "server-test-password-0123",
    "REDIS_AGENT_PASSWORD": "agent-test-password-4567",
    "HF_TOKEN": "",
}


def _filled_secrets(objects: list[dict]) -> dict[tuple[str, str], str]:
    """The Secret template with its placeholders replaced the way a deployer would."""
    filled = {}
    for (name, key), value in _secret_values(objects).items():
        if key == "tokens":
            value = re.sub(r"REPLACE_ME\w*", EXAMPLE_TOKEN_HASH, value)
        elif PLACEHOLDER in value:
            value = f"{key}-test-value"
        filled[(name, key)] = value
    return filled


# ------------------------------------------------------------------------------------------- compose


@pytest.mark.parametrize("path", [COMPOSE, *COMPOSE_OVERRIDES], ids=lambda p: p.name)
def test_compose_file_matches_the_compose_spec(path: Path) -> None:
    proc = _run([_tool("check-jsonschema"), "--builtin-schema", "vendor.compose-spec", str(path)])
    assert proc.returncode == 0, proc.stdout + proc.stderr


def test_every_compose_service_has_a_healthcheck() -> None:
    services = _compose()["services"]
    assert {"redis", "server", "agent", "vllm"} <= set(services)
    for name, svc in services.items():
        check = svc.get("healthcheck")
        assert check and check.get("test") and not check.get("disable"), f"service {name} has no healthcheck"


def test_compose_server_checks_health_and_waits_for_a_healthy_redis() -> None:
    services = _compose()["services"]
    test = " ".join(services["server"]["healthcheck"]["test"])
    assert "http://127.0.0.1:8000/health" in test
    for name in ("server", "agent"):
        assert services[name]["depends_on"]["redis"]["condition"] == "service_healthy", name
    gpu = _compose(DEPLOY / "compose.gpu.yml")["services"]["server"]
    assert gpu["depends_on"]["vllm"]["condition"] == "service_healthy"


def test_compose_vllm_stays_under_the_gpu_profile_with_a_pinned_image() -> None:
    vllm = _compose()["services"]["vllm"]
    assert vllm["profiles"] == ["gpu"]
    assert re.fullmatch(r"vllm/vllm-openai:v\d+\.\d+\.\d+", vllm["image"]), vllm["image"]


def test_compose_requires_the_token_hashes_and_holds_no_secret() -> None:
    env = _compose_env(COMPOSE, "server")
    assert env["USPILOT_AUTH__TOKENS"].startswith("${USPILOT_AUTH__TOKENS:?"), "tokens must come from the environment"
    with pytest.raises(KeyError, match="USPILOT_AUTH__TOKENS"):
        _interpolate(env["USPILOT_AUTH__TOKENS"], {})
    for path in [COMPOSE, *COMPOSE_OVERRIDES]:
        text = path.read_text()
        assert not re.search(r"\b[0-9a-f]{64}\b", text), f"{path.name} holds what looks like a hash or key"
        assert not re.search(r"\bhf_[A-Za-z0-9]{20,}", text), f"{path.name} holds what looks like a HF token"


# ---------------------------------------------------------------------------------- kubernetes: files


def test_kustomization_lists_every_manifest_and_only_existing_files() -> None:
    listed = _kustomization(K8S)["resources"]
    assert len(listed) == len(set(listed)), "a resource is listed twice"
    for name in listed:
        assert (K8S / name).is_file(), f"kustomization.yaml lists {name}, which does not exist"
    unlisted = sorted({p.name for p in _manifest_files()} - set(listed))
    assert not unlisted, f"manifests not in kustomization.yaml: {unlisted}"
    assert {"namespace.yaml", "configmap.yaml", "secret.yaml", "redis.yaml", "server.yaml", "hpa.yaml",
            "pdb.yaml", "vllm.yaml"} <= set(listed)
    for name in _kustomization(GPU_OVERLAY)["resources"]:
        assert (GPU_OVERLAY / name / "kustomization.yaml").is_file(), f"overlay resource {name} is no kustomization"


@pytest.mark.parametrize("version", K8S_VERSIONS)
def test_every_manifest_file_passes_kubernetes_validate_strict(version: str) -> None:
    files = [str(p) for p in _manifest_files()]
    proc = _run([_tool("kubernetes-validate"), "--strict", "--quiet", "-k", version, *files])
    assert proc.returncode == 0, proc.stdout + proc.stderr


@pytest.mark.parametrize("folder", [K8S, GPU_OVERLAY], ids=["base", "gpu-overlay"])
def test_the_kustomization_renders_and_validates(kubectl: str | None, folder: Path, tmp_path: Path) -> None:
    if not kubectl:
        pytest.skip("kubectl is not installed: rendering not checked (the listing check above still ran)")
    objects = _render(kubectl, folder)
    assert all(o["metadata"].get("namespace") == "uspilot" for o in objects if o["kind"] != "Namespace")
    rendered = tmp_path / "rendered.yaml"
    rendered.write_text(yaml.safe_dump_all(objects))
    for version in K8S_VERSIONS:
        proc = _run([_tool("kubernetes-validate"), "--strict", "--quiet", "-k", version, str(rendered)])
        assert proc.returncode == 0, proc.stdout + proc.stderr


# ------------------------------------------------------------------------------ kubernetes: semantics


def test_server_probes_liveness_health_readiness_ready_and_a_generous_startup(base_objects: list[dict]) -> None:
    server = _one(base_objects, "Deployment", SERVER_DEPLOYMENT)
    (container,) = [c for c in server["spec"]["template"]["spec"]["containers"] if c["name"] == "server"]
    assert container["livenessProbe"]["httpGet"]["path"] == "/health"
    assert container["readinessProbe"]["httpGet"]["path"] == "/ready"
    startup = container["startupProbe"]
    assert startup["httpGet"]["path"] == "/health"
    assert startup["periodSeconds"] * startup["failureThreshold"] >= 300, "the startup probe must allow a model load"
    ports = {p["name"]: p["containerPort"] for p in container["ports"]}
    for probe in ("livenessProbe", "readinessProbe", "startupProbe"):
        port = container[probe]["httpGet"]["port"]
        assert ports.get(port, port) == 8000


def test_the_hpa_scales_the_server_deployment_by_its_real_name(base_objects: list[dict]) -> None:
    hpas = [o for o in base_objects if o["kind"] == "HorizontalPodAutoscaler"]
    assert len(hpas) == 1
    hpa = hpas[0]
    assert hpa["apiVersion"] == "autoscaling/v2"
    ref = hpa["spec"]["scaleTargetRef"]
    assert (ref["apiVersion"], ref["kind"], ref["name"]) == ("apps/v1", "Deployment", SERVER_DEPLOYMENT)
    server = _one(base_objects, "Deployment", ref["name"])  # exists under exactly that name
    assert hpa["spec"]["minReplicas"] >= 2 and hpa["spec"]["maxReplicas"] > hpa["spec"]["minReplicas"]
    (metric,) = hpa["spec"]["metrics"]
    assert metric["type"] == "Resource" and metric["resource"]["name"] == "cpu"
    assert metric["resource"]["target"]["type"] == "Utilization"
    # Utilisation is measured against the request: every container of the pod needs a CPU request.
    assert all("cpu" in c["resources"]["requests"] for c in server["spec"]["template"]["spec"]["containers"])
    # The autoscaler owns the replica count; a fixed one in the manifest would reset it on every apply.
    assert "replicas" not in server["spec"]
    assert not [o for o in base_objects if o["kind"] == "HorizontalPodAutoscaler"
                and o["spec"]["scaleTargetRef"]["name"] in {a["metadata"]["name"] for a in _agents(base_objects)}]


def test_the_pdb_selects_the_server_pods(base_objects: list[dict]) -> None:
    pdb = _one(base_objects, "PodDisruptionBudget", SERVER_DEPLOYMENT)
    labels = _one(base_objects, "Deployment", SERVER_DEPLOYMENT)["spec"]["template"]["metadata"]["labels"]
    selector = pdb["spec"]["selector"]["matchLabels"]
    assert selector.items() <= labels.items()
    hpa = _one(base_objects, "HorizontalPodAutoscaler", SERVER_DEPLOYMENT)
    assert 1 <= pdb["spec"]["minAvailable"] < hpa["spec"]["minReplicas"], "the PDB must still let one pod move"


def test_one_agent_per_robot_replicas_1_and_recreate(base_objects: list[dict]) -> None:
    agents = _agents(base_objects)
    assert agents, "no agent Deployment"
    listed = set(_kustomization(K8S)["resources"])
    assert {p.name for p in K8S.glob("agent-*.yaml")} <= listed
    ids = []
    for agent in agents:
        name = agent["metadata"]["name"]
        assert agent["spec"]["replicas"] == 1, name
        assert agent["spec"]["strategy"] == {"type": "Recreate"}, f"{name}: two agents must never drive one robot"
        (container,) = agent["spec"]["template"]["spec"]["containers"]
        robot_id = _env(container)["USPILOT_AGENT_DAEMON__ROBOT_ID"]["value"]
        assert name.endswith(robot_id), f"{name} drives {robot_id}"
        assert agent["spec"]["template"]["metadata"]["labels"]["app.kubernetes.io/instance"] == robot_id
        ids.append(robot_id)
    assert len(ids) == len(set(ids)), f"two agent Deployments drive the same robot: {ids}"


def test_secret_manifests_hold_only_placeholders(base_objects: list[dict]) -> None:
    secrets = [o for o in base_objects if o["kind"] == "Secret"]
    assert {s["metadata"]["name"] for s in secrets} == {"uspilot-auth", "uspilot-redis", "uspilot-hf"}
    suspicious = [
        (r"\b[0-9a-fA-F]{40,}\b", "a long hex string (a hash or key)"),
        (r"\bhf_[A-Za-z0-9]{20,}", "a Hugging Face token"),
        (r"\b(sk|ghp|gho|xox[bp])[-_][A-Za-z0-9]{16,}", "an API token"),
        (r"\bAKIA[0-9A-Z]{16}\b", "an AWS key"),
        (r"\beyJ[A-Za-z0-9_-]{10,}\.", "a JWT"),
        (r"[A-Za-z0-9+/]{32,}={0,2}", "a long base64 string"),
    ]
    for secret in secrets:
        name = secret["metadata"]["name"]
        assert "data" not in secret, f"{name}: use stringData so a reviewer can see the placeholders"
        for key, value in secret["stringData"].items():
            for pattern, what in suspicious:
                assert not re.search(pattern, str(value)), f"{name}/{key} holds what looks like {what}"
            if re.search(r"password|token|secret|key", key):
                assert PLACEHOLDER in str(value), f"{name}/{key} must be a {PLACEHOLDER} placeholder"
    tokens = json.loads(_one(base_objects, "Secret", "uspilot-auth")["stringData"]["tokens"])
    assert tokens and all(PLACEHOLDER in t["sha256"] and t["role"] in {"viewer", "operator"} for t in tokens)


def test_every_env_reference_resolves(base_objects: list[dict], request: pytest.FixtureRequest) -> None:
    """Every configMapRef, secretKeyRef, PVC and $(VAR) names something that exists (else the pod never starts)."""
    renders = [base_objects]
    if shutil.which("kubectl"):
        renders.append(request.getfixturevalue("gpu_objects"))
    for objects in renders:
        secrets = _secret_values(objects)
        for workload in _workloads(objects):
            pod = workload["spec"]["template"]["spec"]
            for container in _containers(pod):
                where = f"{workload['metadata']['name']}/{container['name']}"
                for src in container.get("envFrom", []):
                    _one(objects, "ConfigMap", src["configMapRef"]["name"])
                defined: set[str] = set()
                for item in container.get("env", []):
                    ref = item.get("valueFrom", {}).get("secretKeyRef")
                    if ref and not ref.get("optional"):
                        assert (ref["name"], ref["key"]) in secrets, f"{where}: no Secret key {ref}"
                    for var in _VAR.findall(item.get("value", "")):
                        assert var in defined, f"{where}: $({var}) is used before it is defined"
                    defined.add(item["name"])
                for var in _VAR.findall(" ".join(container.get("args", []) + container.get("command", []))):
                    assert var in defined, f"{where}: $({var}) in the command line is not in env"
            for volume in pod.get("volumes", []):
                if "persistentVolumeClaim" in volume:
                    _one(objects, "PersistentVolumeClaim", volume["persistentVolumeClaim"]["claimName"])


def test_every_container_has_requests_limits_and_runs_as_non_root(base_objects: list[dict]) -> None:
    for workload in _workloads(base_objects):
        pod = workload["spec"]["template"]["spec"]
        name = workload["metadata"]["name"]
        assert pod["securityContext"]["runAsNonRoot"] is True, name
        assert pod["securityContext"].get("runAsUser", 0) != 0, name
        assert pod.get("enableServiceLinks") is False, f"{name}: service links inject *_PORT variables"
        for c in _containers(pod):
            where = f"{name}/{c['name']}"
            for part in ("requests", "limits"):
                assert {"cpu", "memory"} <= set(c["resources"][part]), f"{where}: {part} needs cpu and memory"
            sc = c["securityContext"]
            assert sc["allowPrivilegeEscalation"] is False and sc["capabilities"]["drop"] == ["ALL"], where
            assert sc.get("runAsUser", 1) != 0 and sc.get("privileged") is not True, where


def test_vllm_serves_openai_on_a_gpu_with_the_compose_release(base_objects: list[dict]) -> None:
    vllm = _one(base_objects, "Deployment", "vllm")
    (container,) = vllm["spec"]["template"]["spec"]["containers"]
    assert container["image"] == _compose()["services"]["vllm"]["image"], "k8s and compose pin different vLLM"
    assert str(container["resources"]["limits"]["nvidia.com/gpu"]) == "1"
    ports = {p["name"]: p["containerPort"] for p in container["ports"]}
    probe = container["readinessProbe"]["httpGet"]
    assert probe["path"] == "/health" and ports.get(probe["port"], probe["port"]) == 8000
    assert container["args"][container["args"].index("--port") + 1] == "8000"
    service = _one(base_objects, "Service", "vllm")
    assert service["spec"]["ports"][0]["port"] == 8000
    assert service["spec"]["selector"].items() <= vllm["spec"]["template"]["metadata"]["labels"].items()
    assert vllm["spec"]["replicas"] == 0, "vLLM is off in the base; the GPU overlay turns it on"


def test_the_gpu_overlay_turns_vllm_on_and_points_the_server_at_it(gpu_objects: list[dict]) -> None:
    assert _one(gpu_objects, "Deployment", "vllm")["spec"]["replicas"] == 1
    config = _one(gpu_objects, "ConfigMap", "uspilot-server-config")["data"]
    assert config["USPILOT_LLM__BACKEND"] == "openai"
    assert config["USPILOT_ROUTER__METHOD"] == "zero-shot", "an OpenAI-compatible server has no hidden states"
    service = _one(gpu_objects, "Service", "vllm")
    host, port = service["metadata"]["name"], service["spec"]["ports"][0]["port"]
    assert config["USPILOT_LLM__OPENAI_BASE_URL"] == f"http://{host}:{port}/v1"
    vllm_args = _one(gpu_objects, "Deployment", "vllm")["spec"]["template"]["spec"]["containers"][0]["args"]
    assert config["USPILOT_LLM__OPENAI_MODEL"] == vllm_args[vllm_args.index("--model") + 1]


# --------------------------------------------------------------------- settings: names must be fields


def _field_path_exists(model: type, parts: list[str]) -> bool:
    from pydantic import BaseModel

    for i, part in enumerate(parts):
        fields = model.model_fields
        if part not in fields:
            return False
        annotation = fields[part].annotation
        if i < len(parts) - 1:
            if not (isinstance(annotation, type) and issubclass(annotation, BaseModel)):
                return False
            model = annotation
    return True


def _server_env_names(base: list[dict], gpu: list[dict]) -> set[str]:
    names = set()
    for path in [COMPOSE, *COMPOSE_OVERRIDES]:
        names |= set(_compose_env(path, "server"))
    for objects in (base, gpu):
        names |= set(_one(objects, "ConfigMap", "uspilot-server-config")["data"])
        server = _one(objects, "Deployment", SERVER_DEPLOYMENT)
        for c in server["spec"]["template"]["spec"]["containers"]:
            names |= set(_env(c))
    return {n for n in names if n.startswith("USPILOT_")}


def _agent_env_names(base: list[dict]) -> set[str]:
    names = set()
    for path in [COMPOSE, *COMPOSE_OVERRIDES]:
        names |= set(_compose_env(path, "agent"))
    for agent in _agents(base):
        for c in agent["spec"]["template"]["spec"]["containers"]:
            names |= set(_env(c))
    return {n for n in names if n.startswith("USPILOT_AGENT_")}


def _unknown(names: set[str], model: type, prefix: str) -> list[str]:
    return sorted(n for n in names if not _field_path_exists(model, n[len(prefix):].lower().split("__")))


@pytest.fixture(scope="module")
def overlay_or_base(base_objects: list[dict], kubectl: str | None) -> list[dict]:
    return _render(kubectl, GPU_OVERLAY) if kubectl else base_objects


def test_server_env_names_are_settings_fields(base_objects: list[dict], overlay_or_base: list[dict]) -> None:
    from server.settings import Settings

    names = _server_env_names(base_objects, overlay_or_base)
    assert "USPILOT_REDIS_URL" in names and "USPILOT_LLM__BACKEND" in names
    unknown = [n for n in _unknown(names, Settings, "USPILOT_") if n not in PENDING_SERVER_ENV]
    assert not unknown, f"not fields of server.settings.Settings: {unknown}"


def test_new_server_env_names_are_settings_fields(base_objects: list[dict], overlay_or_base: list[dict]) -> None:
    from server.settings import Settings

    names = _server_env_names(base_objects, overlay_or_base)
    assert PENDING_SERVER_ENV <= names, f"the deployment files do not set {sorted(PENDING_SERVER_ENV - names)}"
    missing = _unknown(PENDING_SERVER_ENV, Settings, "USPILOT_")
    if missing:
        pytest.skip(f"server/settings.py has no field yet for {missing} (issue 7 adds them); only this check "
                    "is skipped")


def test_agent_env_names_are_agent_settings_fields(base_objects: list[dict]) -> None:
    from robot_agent.settings import AgentSettings

    names = _agent_env_names(base_objects)
    assert {"USPILOT_AGENT_DAEMON__REDIS_URL", "USPILOT_AGENT_DAEMON__ROBOT_ID"} <= names
    assert not _unknown(names, AgentSettings, "USPILOT_AGENT_"), "not fields of AgentSettings"


@pytest.fixture
def clean_env(monkeypatch: pytest.MonkeyPatch) -> pytest.MonkeyPatch:
    for name in list(os.environ):
        if name.startswith("USPILOT_"):
            monkeypatch.delenv(name)
    return monkeypatch


def _server_settings_from(env: dict[str, str], monkeypatch: pytest.MonkeyPatch):  # -> Settings
    from server.settings import Settings

    missing = _unknown(PENDING_SERVER_ENV, Settings, "USPILOT_")
    if missing:
        pytest.skip(f"server/settings.py has no field yet for {missing}")
    for name, value in env.items():
        monkeypatch.setenv(name, value)
    return Settings(_env_file=None)


def test_compose_server_environment_parses_into_settings(clean_env: pytest.MonkeyPatch) -> None:
    env = {k: _interpolate(v, EXAMPLE_VALUES) for k, v in _compose_env(COMPOSE, "server").items()}
    acl_env = _compose_env(DEPLOY / "compose.redis-acl.yml", "server")
    acl = {k: _interpolate(v, EXAMPLE_VALUES) for k, v in acl_env.items()}
    settings = _server_settings_from({**env, **acl}, clean_env)
    assert [(t.name, t.role, t.sha256) for t in settings.auth.tokens] == [("demo", "operator", EXAMPLE_TOKEN_HASH)]
    assert settings.cors_origins == [] and settings.log_format == "text"
    assert settings.redis_username == "uspilot-server"
    assert settings.redis_password.get_secret_value() == EXAMPLE_VALUES["REDIS_SERVER_PASSWORD"]


def test_k8s_server_environment_parses_into_settings(base_objects: list[dict], clean_env: pytest.MonkeyPatch) -> None:
    server = _one(base_objects, "Deployment", SERVER_DEPLOYMENT)
    (container,) = [c for c in server["spec"]["template"]["spec"]["containers"] if c["name"] == "server"]
    env = _expand_k8s_env(container, base_objects, _filled_secrets(base_objects))
    settings = _server_settings_from(env, clean_env)
    assert {t.role for t in settings.auth.tokens} == {"operator", "viewer"}
    assert settings.log_format == "json" and all(o.startswith("https://") for o in settings.cors_origins)
    assert settings.redis_username == "uspilot-server" and settings.port == 8000 and settings.host == "0.0.0.0"


def test_k8s_token_placeholder_is_refused_by_the_settings(base_objects: list[dict],
                                                          clean_env: pytest.MonkeyPatch) -> None:
    """A Secret applied without filling in the template stops the server instead of running."""
    from pydantic import ValidationError

    server = _one(base_objects, "Deployment", SERVER_DEPLOYMENT)
    (container,) = [c for c in server["spec"]["template"]["spec"]["containers"] if c["name"] == "server"]
    env = _expand_k8s_env(container, base_objects, _secret_values(base_objects))
    with pytest.raises(ValidationError, match="sha256"):
        _server_settings_from(env, clean_env)


def test_agent_environments_parse_into_agent_settings(base_objects: list[dict], clean_env: pytest.MonkeyPatch) -> None:
    from robot_agent.settings import AgentSettings

    agent = _one(base_objects, "Deployment", "uspilot-agent-robot-1")
    env = _expand_k8s_env(agent["spec"]["template"]["spec"]["containers"][0], base_objects,
                          _filled_secrets(base_objects))
    compose_acl = {**_compose_env(COMPOSE, "agent"), **_compose_env(DEPLOY / "compose.redis-acl.yml", "agent")}
    cases = [
        (env, "redis://uspilot-agent:agent-password-test-value@redis:6379/0"),
        (_compose_env(COMPOSE, "agent"), "redis://redis:6379/0"),
        ({k: _interpolate(v, EXAMPLE_VALUES) for k, v in compose_acl.items()},
         f"redis://uspilot-agent:{EXAMPLE_VALUES['REDIS_AGENT_PASSWORD']}@redis:6379/0"),
    ]
    for values, url in cases:
        for name, value in values.items():
            clean_env.setenv(name, value)
        settings = AgentSettings()
        assert (settings.daemon.robot_id, settings.daemon.redis_url) == ("robot-1", url)


# ----------------------------------------------------- Redis ACL lines and the agent healthcheck, live


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def acl_redis(request: pytest.FixtureRequest) -> Iterator[tuple[int, dict[str, str]]]:
    """A throwaway redis-server started with the ACL arguments of one deployment file."""
    server_bin = shutil.which("redis-server")
    if server_bin is None:
        pytest.skip("redis-server is not installed: the ACL lines are not run (scripts/test.sh installs it)")
    source, args, creds = request.param()
    port = _free_port()
    proc = subprocess.Popen([server_bin, *args, "--port", str(port), "--bind", "127.0.0.1", "--daemonize", "no"],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        import redis

        deadline = time.monotonic() + 10
        while True:
            try:
                redis.Redis(port=port, socket_connect_timeout=1).ping()
                break
            except redis.ResponseError:  # it answers, if not as the file says: the test tells
                break
            except redis.ConnectionError:
                if proc.poll() is not None or time.monotonic() > deadline:
                    proc.kill()
                    pytest.fail(f"redis-server refused the arguments of {source}:\n{proc.communicate()[0]}")
                time.sleep(0.05)
        yield port, creds
    finally:
        if proc.poll() is None:
            proc.terminate()
            proc.wait(timeout=10)


def _k8s_redis() -> tuple[str, list[str], dict[str, str]]:
    objects = [o for p in _manifest_files() for o in _load_all(p)]
    secrets = _filled_secrets(objects)
    container = _one(objects, "Deployment", "redis")["spec"]["template"]["spec"]["containers"][0]
    env = _expand_k8s_env(container, objects, secrets)
    args = [_VAR.sub(lambda m: env[m.group(1)], a) for a in container["args"]]
    users = {"server": (secrets[("uspilot-redis", "server-username")], secrets[("uspilot-redis", "server-password")]),
             "agent": (secrets[("uspilot-redis", "agent-username")], secrets[("uspilot-redis", "agent-password")])}
    return "deployments/k8s/redis.yaml", args, {f"{k}_{i}": v[i] for k, v in users.items() for i in (0, 1)}


def _compose_redis() -> tuple[str, list[str], dict[str, str]]:
    command = _compose(DEPLOY / "compose.redis-acl.yml")["services"]["redis"]["command"]
    assert command[0] == "redis-server"
    args = [_interpolate(str(a), EXAMPLE_VALUES) for a in command[1:]]
    agent_url = _interpolate(_compose_env(DEPLOY / "compose.redis-acl.yml", "agent")["USPILOT_AGENT_DAEMON__REDIS_URL"],
                             EXAMPLE_VALUES)
    agent_user = re.match(r"redis://([^:]+):", agent_url).group(1)
    server_user = _compose_env(DEPLOY / "compose.redis-acl.yml", "server")["USPILOT_REDIS_USERNAME"]
    return "deployments/compose.redis-acl.yml", args, {
        "server_0": server_user, "server_1": EXAMPLE_VALUES["REDIS_SERVER_PASSWORD"],
        "agent_0": agent_user, "agent_1": EXAMPLE_VALUES["REDIS_AGENT_PASSWORD"]}


@pytest.mark.parametrize("acl_redis", [_k8s_redis, _compose_redis], indirect=True, ids=["k8s", "compose"])
def test_redis_acl_users_work_as_documented(acl_redis: tuple[int, dict[str, str]]) -> None:
    import redis

    port, creds = acl_redis
    anonymous = redis.Redis(port=port)
    assert anonymous.ping() is True  # the probes' and healthcheck's redis-cli ping
    with pytest.raises(redis.exceptions.NoPermissionError):
        anonymous.set("uspilot:x", "1")
    with pytest.raises(redis.exceptions.AuthenticationError):
        redis.Redis(port=port, username=creds["server_0"], password="wrong").ping()
    for who in ("server", "agent"):
        client = redis.Redis(port=port, username=creds[f"{who}_0"], password=creds[f"{who}_1"])
        client.xadd(f"uspilot:robot-1:{who}", {"k": "v"})
        client.xgroup_create("uspilot:robot-1:commands", f"g-{who}", id="0", mkstream=True)
        sha = client.script_load("return redis.call('GET', KEYS[1])")
        assert client.evalsha(sha, 1, "uspilot:robot-1:estop") is None
        client.pubsub().subscribe("uspilot:any")
        client.time()
        with pytest.raises(redis.exceptions.NoPermissionError):
            client.set("elsewhere", "1")
        with pytest.raises(redis.exceptions.NoPermissionError):
            client.flushall()


def _heartbeat_checks(base_objects: list[dict]) -> list[tuple[str, str]]:
    checks = [("compose", _compose()["services"]["agent"]["healthcheck"]["test"])]
    agent = _one(base_objects, "Deployment", "uspilot-agent-robot-1")
    container = agent["spec"]["template"]["spec"]["containers"][0]
    checks += [(f"k8s {p}", container[p]["exec"]["command"]) for p in ("startupProbe", "livenessProbe")]
    scripts = []
    for where, cmd in checks:
        if cmd[0] == "CMD":
            cmd = cmd[1:]
        assert cmd[:2] == ["python", "-c"], where
        scripts.append((where, cmd[2]))
    return scripts


@pytest.mark.parametrize("acl_redis", [_k8s_redis], indirect=True, ids=["k8s-acl"])
def test_the_agent_heartbeat_check_tells_a_beating_agent_from_a_silent_one(
        acl_redis: tuple[int, dict[str, str]], base_objects: list[dict]) -> None:
    import redis

    port, creds = acl_redis
    url = f"redis://{creds['agent_0']}:{creds['agent_1']}@127.0.0.1:{port}/0"
    client = redis.Redis.from_url(url)
    env = {k: v for k, v in os.environ.items() if not k.startswith("USPILOT_")}
    env |= {"USPILOT_AGENT_DAEMON__REDIS_URL": url, "USPILOT_AGENT_DAEMON__ROBOT_ID": "robot-7"}
    for where, script in _heartbeat_checks(base_objects):
        client.delete("uspilot:robot-7:heartbeat")
        silent = _run([sys.executable, "-c", script], env=env)
        assert silent.returncode == 1, f"{where}: no heartbeat must be unhealthy\n{silent.stderr}"
        now_ms = int(client.time()[0]) * 1000
        client.xadd("uspilot:robot-7:heartbeat", {"v": "1"}, id=f"{now_ms - 60_000}-0")
        stale = _run([sys.executable, "-c", script], env=env)
        assert stale.returncode == 1, f"{where}: a minute-old heartbeat must be unhealthy"
        client.xadd("uspilot:robot-7:heartbeat", {"v": "1"})
        fresh = _run([sys.executable, "-c", script], env=env)
        assert fresh.returncode == 0, f"{where}: a fresh heartbeat must be healthy\n{fresh.stderr}"
    down = _run([sys.executable, "-c", _heartbeat_checks(base_objects)[0][1]],
                env=env | {"USPILOT_AGENT_DAEMON__REDIS_URL": f"redis://127.0.0.1:{_free_port()}/0"})
    assert down.returncode != 0, "Redis unreachable must be unhealthy"


# ------------------------------------------------------------------------------------------ dockerfiles


@pytest.mark.parametrize("dockerfile", DOCKERFILES, ids=lambda p: p.name)
def test_hadolint_finds_nothing(dockerfile: Path) -> None:
    proc = _run([_tool("hadolint"), "--no-color", str(dockerfile)])
    assert proc.returncode == 0, proc.stdout + proc.stderr
