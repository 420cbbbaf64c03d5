"""docker/ cannot be built here (no Docker engine): check what can be checked statically."""

from pathlib import Path

import pytest

DOCKER = Path(__file__).resolve().parents[3] / "docker"


def test_compose_parses_and_wires_server_and_workers():
    yaml = pytest.importorskip("yaml", reason="PyYAML is not installed in this venv")
    compose = yaml.safe_load((DOCKER / "compose.yaml").read_text())
    services = compose["services"]
    assert services["server"]["build"]["dockerfile"] == "docker/Dockerfile"
    assert services["worker"]["build"]["dockerfile"] == "docker/Dockerfile.worker"
    assert "uspc-data:/data" in services["server"]["volumes"]
    assert "uspc-data" in compose["volumes"]
    assert "replicas" in services["worker"]["deploy"]
    assert services["worker"]["depends_on"]["server"]["condition"] == "service_healthy"
    assert "server:50051" in services["worker"]["command"]


def test_server_dockerfile_shape():
    text = (DOCKER / "Dockerfile").read_text()
    assert text.count("\nFROM ") + text.startswith("FROM ") >= 3  # builder, probe, runtime
    assert "cargo build --release --locked" in text
    assert "HEALTHCHECK" in text and "grpc_health_probe" in text
    user = [line for line in text.splitlines() if line.startswith("USER ")]
    assert user and not user[-1].split()[1].startswith(("0", "root"))
    assert 'VOLUME ["/data"]' in text


def test_worker_dockerfile_shape():
    text = (DOCKER / "Dockerfile.worker").read_text()
    assert text.startswith("#") and "FROM python:3.10-slim" in text
    assert "safety-gymnasium==1.0.0" in text and "uspc-worker" in text
    assert any(line.startswith("USER ") for line in text.splitlines())
