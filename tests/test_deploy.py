"""The deployment files, checked statically (no Docker engine or cluster here): the Dockerfile
and .dockerignore, the compose file against the Compose Specification, the Grafana provisioning,
the Kubernetes manifests against the Kubernetes schemas, the Prometheus config with promtool;
and the multiprocess metrics directory that `python -m service` sets up."""

import fnmatch
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import kubernetes_validate
import pytest
import yaml
from dockerfile_parse import DockerfileParser

from service.__main__ import MULTIPROC_DIR, multiprocess_dir
from service.settings import Settings

from servers import prometheus_binary  # from tests/; fails under CI without the Debian package

ROOT = Path(__file__).resolve().parents[1]
# The schemas of an older minor that clusters still run and of the newest that the package ships.
KUBERNETES_VERSIONS = ("1.30.0", kubernetes_validate.latest_version())


# --- the image ---------------------------------------------------------------------------

def dockerfile() -> DockerfileParser:
    return DockerfileParser(str(ROOT / "Dockerfile"))


def stages(parser: DockerfileParser) -> list[list[dict]]:
    """The instructions of each stage (from its FROM on)."""
    result = []
    for instruction in parser.structure:
        if instruction["instruction"] == "FROM":
            result.append([])
        if result:
            result[-1].append(instruction)
    return result


def values(instructions: list[dict], name: str) -> list[str]:
    return [i["value"] for i in instructions if i["instruction"] == name]


def test_the_dockerfile_is_multi_stage_on_a_base_image_argument():
    parser = dockerfile()
    build, runtime = stages(parser)[-2:]
    assert len(stages(parser)) >= 2
    # a global ARG picks the base (python:3.11-slim, or a CUDA image) for every stage
    global_args = values(parser.structure[:parser.structure.index(build[0])], "ARG")
    assert any(a.startswith("BASE_IMAGE=python:3.11-slim") for a in global_args), global_args
    assert all(v.split()[0] == "${BASE_IMAGE}" for v in values(parser.structure, "FROM"))
    # torch pinned to the version this project tests with, the CPU wheel index by default
    assert "TORCH_VERSION=2.13.0" in values(build, "ARG")
    assert "TORCH_INDEX_URL=https://download.pytorch.org/whl/cpu" in values(build, "ARG")
    assert any("torch==${TORCH_VERSION}" in run and "${TORCH_INDEX_URL}" in run
               for run in values(build, "RUN"))
    assert any(c.startswith("--from=build /opt/venv") for c in values(runtime, "COPY"))


def test_the_image_runs_the_default_bundle_as_a_non_root_user():
    runtime = stages(dockerfile())[-1]
    [user] = values(runtime, "USER")
    assert user.split(":")[0] not in ("root", "0")
    assert "checkpoints/default ./checkpoints/default" in values(runtime, "COPY")
    env = dict(e.split("=", 1) for v in values(runtime, "ENV") for e in v.split())
    assert env["DSPP_BUNDLE"] == "/app/checkpoints/default" and env["DSPP_HOST"] == "0.0.0.0"
    assert values(runtime, "EXPOSE") == [env["DSPP_PORT"]]
    [healthcheck] = values(runtime, "HEALTHCHECK")
    # the probe follows DSPP_PORT, the image's port by default
    assert "http://127.0.0.1:%s/healthz" in healthcheck
    assert f"os.environ.get('DSPP_PORT', '{env['DSPP_PORT']}')" in healthcheck
    assert values(runtime, "CMD") == ['["python", "-m", "service"]']
    assert (ROOT / "checkpoints" / "default" / "manifest.json").exists()


def dockerignored(path: str, patterns: list[str]) -> bool:
    """Docker's rule for a path of the build context: the last pattern that matches the path or
    one of its parent directories decides; `!` re-includes."""
    ignored = False
    parts = path.split("/")
    prefixes = ["/".join(parts[:n]) for n in range(1, len(parts) + 1)]
    for pattern in patterns:
        negated, pattern = pattern.startswith("!"), pattern.lstrip("!").rstrip("/")
        if any(fnmatch.fnmatchcase(prefix, pattern) or (pattern.startswith("**/") and
               fnmatch.fnmatchcase(prefix.rsplit("/", 1)[-1], pattern[3:]))
               for prefix in prefixes):
            ignored = not negated
    return ignored


def test_dockerignore_keeps_caches_venvs_and_data_out_and_the_bundle_in():
    lines = (ROOT / ".dockerignore").read_text().splitlines()
    patterns = [line.strip() for line in lines if line.strip() and not line.startswith("#")]
    for path in (".venv/bin/python", "data/shapes/vertices.npy", "runs/default/state.pt",
                 ".cache/gltf-validator/package.json", "service/__pycache__/app.cpython-311.pyc",
                 ".git/HEAD", "checkpoints/other/manifest.json", "tests/test_service.py"):
        assert dockerignored(path, patterns), path
    for path in ("checkpoints/default/manifest.json", "checkpoints/default/weights.safetensors",
                 "service/app.py", "model/bundle.py", "pyproject.toml", "README.md"):
        assert not dockerignored(path, patterns), path


# --- the local stack ---------------------------------------------------------------------

def compose() -> dict:
    return yaml.safe_load((ROOT / "docker-compose.yml").read_text())


def test_the_compose_file_follows_the_compose_specification():
    result = subprocess.run([sys.executable, "-m", "check_jsonschema", "--builtin-schema",
                             "vendor.compose-spec", str(ROOT / "docker-compose.yml")],
                            capture_output=True, text=True, timeout=120, check=False)
    assert result.returncode == 0, result.stdout + result.stderr


def mounts(service: dict) -> dict[str, Path]:
    """Container path -> host path of a compose service's bind mounts."""
    result = {}
    for volume in service.get("volumes", []):
        host, container = volume.split(":")[:2]
        result[container] = ROOT / host
    return result


def test_the_stack_references_files_that_exist_and_each_other():
    services = compose()["services"]
    assert set(services) == {"dspp", "prometheus", "grafana"}
    assert (ROOT / services["dspp"]["build"] / "Dockerfile").exists()
    for service in services.values():
        for host in mounts(service).values():
            assert host.exists(), host

    # Prometheus scrapes the service by its compose name and port
    prometheus_config = mounts(services["prometheus"])["/etc/prometheus/prometheus.yml"]
    config = yaml.safe_load(prometheus_config.read_text())
    [job] = [j for j in config["scrape_configs"] if j["job_name"] == "dspp"]
    port = Settings.model_fields["port"].default
    assert job["static_configs"][0]["targets"] == [f"dspp:{port}"]
    assert any(p.endswith(f":{port}") for p in services["dspp"]["ports"])

    # Grafana: the data source is the prometheus service, the dashboards folder is mounted
    grafana = mounts(services["grafana"])
    provisioning = grafana["/etc/grafana/provisioning"]
    [source] = yaml.safe_load((provisioning / "datasources" / "prometheus.yml").read_text())[
        "datasources"]
    assert source["type"] == "prometheus" and source["url"] == "http://prometheus:9090"
    [provider] = yaml.safe_load((provisioning / "dashboards" / "dspp.yml").read_text())[
        "providers"]
    dashboards = grafana[provider["options"]["path"]]
    assert (dashboards / "dspp.json").exists()
    home = services["grafana"]["environment"]["GF_DASHBOARDS_DEFAULT_HOME_DASHBOARD_PATH"]
    assert home == provider["options"]["path"] + "/dspp.json"


def test_panels_use_the_provisioned_data_source():
    source = yaml.safe_load((ROOT / "deploy/grafana/provisioning/datasources/prometheus.yml")
                            .read_text())["datasources"][0]
    dashboard = json.loads((ROOT / "deploy/grafana/dashboards/dspp.json").read_text())
    assert dashboard["panels"]
    for panel in dashboard["panels"]:
        assert panel["datasource"] == {"type": "prometheus", "uid": source["uid"]}, panel["title"]
        assert panel["targets"], panel["title"]


@pytest.mark.slow
def test_promtool_accepts_the_prometheus_config():
    promtool = Path(prometheus_binary()).with_name("promtool")
    promtool = str(promtool) if promtool.exists() else shutil.which("promtool")
    assert promtool, "promtool comes with the prometheus package"
    result = subprocess.run([promtool, "check", "config",
                             str(ROOT / "deploy" / "prometheus" / "prometheus.yml")],
                            capture_output=True, text=True, timeout=60, check=False)
    assert result.returncode == 0, result.stdout + result.stderr


# --- Kubernetes --------------------------------------------------------------------------

def manifests() -> dict[str, dict]:
    """kind -> resource, over every file of deploy/k8s/."""
    resources = {}
    for path in sorted((ROOT / "deploy" / "k8s").glob("*.yaml")):
        for resource in yaml.safe_load_all(path.read_text()):
            resources[resource["kind"]] = resource
    return resources


def test_kubernetes_manifests_pass_the_schemas():
    resources = manifests()
    assert set(resources) == {"Deployment", "Service", "HorizontalPodAutoscaler"}
    for version in KUBERNETES_VERSIONS:
        for resource in resources.values():
            kubernetes_validate.validate(resource, version, strict=True)


def test_the_schema_check_rejects_a_misspelt_field():
    deployment = manifests()["Deployment"]
    container = deployment["spec"]["template"]["spec"]["containers"][0]
    container["readinesProbe"] = container.pop("readinessProbe")
    with pytest.raises(kubernetes_validate.ValidationError):
        kubernetes_validate.validate(deployment, KUBERNETES_VERSIONS[0], strict=True)


def test_the_deployment_probes_the_service_and_the_hpa_scales_it():
    resources = manifests()
    deployment, service, hpa = (resources[k] for k in ("Deployment", "Service",
                                                        "HorizontalPodAutoscaler"))
    pod = deployment["spec"]["template"]
    [container] = pod["spec"]["containers"]
    env = {e["name"]: e["value"] for e in container["env"]}
    [port] = container["ports"]
    assert port["containerPort"] == int(env["DSPP_PORT"]) and env["DSPP_HOST"] == "0.0.0.0"
    assert container["readinessProbe"]["httpGet"] == {"path": "/readyz", "port": port["name"]}
    assert container["livenessProbe"]["httpGet"] == {"path": "/healthz", "port": port["name"]}
    assert pod["spec"]["securityContext"]["runAsNonRoot"] is True
    labels = pod["metadata"]["labels"].items()
    assert deployment["spec"]["selector"]["matchLabels"].items() <= labels
    assert service["spec"]["selector"].items() <= pod["metadata"]["labels"].items()
    assert service["spec"]["ports"][0]["targetPort"] == port["name"]
    target = hpa["spec"]["scaleTargetRef"]
    assert (target["kind"], target["name"]) == ("Deployment", deployment["metadata"]["name"])
    assert 1 <= hpa["spec"]["minReplicas"] <= hpa["spec"]["maxReplicas"]
    assert "cpu" in container["resources"]["requests"]  # utilisation targets need a request


# --- the multiprocess metrics directory --------------------------------------------------

def test_a_temporary_metrics_dir_is_made_for_the_workers_and_removed(monkeypatch):
    monkeypatch.delenv(MULTIPROC_DIR, raising=False)
    with multiprocess_dir() as path:
        assert path.is_dir() and os.environ[MULTIPROC_DIR] == str(path)
        (path / "histogram_1.db").write_bytes(b"")
    assert not path.exists() and MULTIPROC_DIR not in os.environ


def test_a_given_metrics_dir_is_emptied_of_an_earlier_run(monkeypatch, tmp_path):
    given = tmp_path / "metrics"
    given.mkdir()
    (given / "histogram_123.db").write_bytes(b"old counts")
    (given / "notes.txt").write_text("not ours")
    monkeypatch.setenv(MULTIPROC_DIR, str(given))
    with multiprocess_dir() as path:
        assert path == given and sorted(p.name for p in given.iterdir()) == ["notes.txt"]
    assert os.environ[MULTIPROC_DIR] == str(given)
