"""Deployment files stay runnable without a Docker engine: compose parses, every command is a real CLI
command, the mounted machines file loads, and the README's configuration reference matches the settings."""

from __future__ import annotations

import re
from pathlib import Path

import yaml
from typer.testing import CliRunner

from beamtune_cli import app as cli
from machine_interface.config import load_machines
from service.settings import AuthSettings, Settings

ROOT = Path(__file__).resolve().parents[2]


def _compose() -> dict:
    return yaml.safe_load((ROOT / "docker-compose.yml").read_text())


def test_compose_services_and_commands() -> None:
    services = _compose()["services"]
    assert {"postgres", "redis", "migrate", "api", "worker", "scheduler"} <= set(services)
    for name in ("postgres", "redis", "api", "worker", "scheduler"):
        assert "healthcheck" in services[name], name
    assert "ports" not in services["worker"] and "container_name" not in services["worker"]  # --scale worker=N
    assert services["api"]["depends_on"]["migrate"]["condition"] == "service_completed_successfully"
    assert set(_compose()["volumes"]) == {"pgdata", "redisdata"}
    for name in ("migrate", "api", "worker", "scheduler"):
        command = services[name]["command"]
        assert command[0] == "beamtune", name
        args = [a for a in command[1:] if a != "--log-json"]
        words = [a for a in args if not a.startswith("-")][:2]
        sub = words[:2] if words[0] == "db" else words[:1]
        out = CliRunner().invoke(cli, [*sub, "--help"], terminal_width=200)
        assert out.exit_code == 0, (name, out.output)
        for option in [a for a in args if a.startswith("--")]:
            assert option in out.output, (name, option)
        env = services[name]["environment"]
        assert set(env) <= {f"BEAMTUNE_{k.upper()}" for k in Settings.model_fields} | {"BEAMTUNE_LOG_JSON"}
    mount = services["api"]["volumes"][0].split(":")
    assert "fermi-sim" in load_machines(ROOT / mount[0])


def test_dockerfile() -> None:
    text = (ROOT / "Dockerfile").read_text()
    for needed in ("FROM python:3.11", "constraints.txt", "COPY migrations", "HEALTHCHECK", '"beamtune"'):
        assert needed in text, needed


def test_readme_configuration_reference_matches_settings() -> None:
    """Every setting appears in the README table with its default, and nothing else does."""
    section = (ROOT / "README.md").read_text().split("### Configuration reference", 1)[1].split("\n### ", 1)[0]
    rows = dict(re.findall(r"^\| `(BEAMTUNE_[A-Z_]+)` \| `([^`]*)` \|", section, flags=re.M))
    expected = {f"BEAMTUNE_{k.upper()}": v.default for k, v in Settings.model_fields.items() if k != "auth"}
    expected |= {f"BEAMTUNE_AUTH_{k.upper()}": v.default for k, v in AuthSettings.model_fields.items()}
    expected |= {"BEAMTUNE_LOG_JSON": False, "BEAMTUNE_LOG_LEVEL": "INFO", "BEAMTUNE_URL": "http://127.0.0.1:8000",
                 "BEAMTUNE_API_KEY": None}
    assert set(rows) == set(expected)
    for name, default in expected.items():
        assert rows[name] == ("unset" if default is None else str(default).lower() if isinstance(default, bool)
                              else str(default)), name
