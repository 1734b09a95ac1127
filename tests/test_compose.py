"""docker-compose.yml and Dockerfile, checked against the CLI without a Docker engine.

Every service's command must parse with that service's own argparse parser
(the ``build_parser`` of its ``__main__`` module, or of ``gcs.monitor``),
name an existing scenario, and follow the SITL port plan of
:mod:`cotrack.service`: one base port for all, one agent per UAV of the
scenario, the monitor on ``B + 99``. The Dockerfile must install the package
the README's way, from everything the package build needs, as a non-root user.
"""

from __future__ import annotations

import argparse
import importlib
import re
import tomllib
from pathlib import Path

import pytest
import yaml

from cotrack.config import load_scenario
from cotrack import service as svc

ROOT = Path(__file__).resolve().parent.parent
COMPOSE = ROOT / "docker-compose.yml"
DOCKERFILE = ROOT / "Dockerfile"
SITL_MODULES = {"sim_bridge": "sim_bridge.__main__", "gcs": "gcs.__main__", "uav_agent": "uav_agent.__main__"}
TOOL_MODULES = {"gcs.monitor": "gcs.monitor"}


@pytest.fixture(scope="module")
def compose() -> dict:
    return yaml.safe_load(COMPOSE.read_text())


def _parse(service: str, command: list[str]) -> tuple[str, argparse.Namespace]:
    """``python -m MODULE ARGS`` -> (module, namespace parsed by MODULE's own build_parser)."""
    assert isinstance(command, list) and all(isinstance(a, str) for a in command), \
        f"{service}: command must be an exec-form list of strings (no shell)"
    assert command[:2] == ["python", "-m"], f"{service}: expected `python -m <service>` (got {command[:2]})"
    module = command[2]
    target = {**SITL_MODULES, **TOOL_MODULES}.get(module)
    assert target, f"{service}: unknown entry point {module!r}"
    parser = importlib.import_module(target).build_parser()
    try:
        args = parser.parse_args(command[3:])
    except SystemExit:
        pytest.fail(f"{service}: its command does not parse: {' '.join(command)}")
    return module, args


def _sitl(compose: dict) -> dict[str, tuple[str, argparse.Namespace]]:
    return {name: _parse(name, spec["command"]) for name, spec in compose["services"].items()
            if spec["command"][2] in SITL_MODULES}


def test_every_command_parses_and_names_an_existing_scenario(compose):
    services = compose["services"]
    assert services, "no services"
    for name, spec in services.items():
        module, args = _parse(name, spec["command"])
        if module in SITL_MODULES:
            s = svc.scenario_from_args(args)  # raises for an unknown preset or a bad override
            assert s.name == args.scenario
            assert not args.exit_with_parent  # a container's service has no launcher to follow


def test_one_simulator_one_gcs_and_one_agent_per_uav(compose):
    sitl = _sitl(compose)
    modules = [m for m, _a in sitl.values()]
    assert modules.count("sim_bridge") == 1 and modules.count("gcs") == 1
    scenarios = {a.scenario for _m, a in sitl.values()}
    assert scenarios == {"demo"}  # the default scenario
    s = load_scenario("demo")
    ids = sorted(a.id for m, a in sitl.values() if m == "uav_agent")
    assert ids == list(range(1, s.uavs.count + 1)) == [1, 2]
    # Every process of one SITL must fly the same mission on the same clock.
    for key in ("seed", "duration", "speedup", "base_port", "host", "signing_key"):
        values = {getattr(a, key) for _m, a in sitl.values()}
        assert len(values) == 1, f"services disagree on --{key.replace('_', '-')}: {values}"


def test_ports_follow_the_port_plan(compose):
    sitl = _sitl(compose)
    (_m, gcs_args), = [(m, a) for m, a in sitl.values() if m == "gcs"]
    base = gcs_args.base_port
    assert base == svc.DEFAULT_BASE_PORT
    assert gcs_args.host == "127.0.0.1"  # loopback: shared through the host's network stack
    forward = None if gcs_args.no_forward else svc.parse_hostport(gcs_args.forward)
    assert forward == svc.DEFAULT_FORWARD  # where QGroundControl and MAVProxy listen by default
    n = load_scenario(gcs_args.scenario).uavs.count
    plan = svc.PortPlan(base, tuple(range(1, n + 1)), gcs_args.host, forward)
    bound = plan.bound_ports()
    assert len(set(bound)) == len(bound) and forward[1] not in bound
    # The monitor talks to the gcs's monitor port B + 99.
    for name, spec in compose["services"].items():
        module, args = _parse(name, spec["command"])
        if module == "gcs.monitor":
            if args.base_port is not None:
                target = ("127.0.0.1", args.base_port + svc.MONITOR_OFFSET)
            else:
                target = svc.parse_hostport(args.connect or f"127.0.0.1:{svc.DEFAULT_BASE_PORT + svc.MONITOR_OFFSET}")
            assert target == (plan.host, plan.monitor) == ("127.0.0.1", 14699)
            assert spec.get("profiles"), "the monitor must not start with `docker compose up`"


def test_services_share_one_image_and_the_host_network(compose):
    for name, spec in compose["services"].items():
        assert spec.get("network_mode") == "host", f"{name}: the port plan is on loopback"
        assert "ports" not in spec and "networks" not in spec, f"{name}: meaningless with host networking"
        assert spec.get("build") == "." and spec.get("image") == "cotrack:latest", name
        assert spec.get("restart", "no") == "no", f"{name}: a finished mission must not restart"
    gcs = compose["services"]["gcs"]
    (_m, args) = _parse("gcs", gcs["command"])
    mounts = [v.split(":")[1] for v in gcs.get("volumes", [])]
    assert args.out and any(args.out.startswith(m.rstrip("/") + "/") or args.out == m for m in mounts), \
        "the gcs's --out must be on a volume, or the summary is lost with the container"
    for v in gcs.get("volumes", []):
        assert v.split(":")[0] in (compose.get("volumes") or {}), f"undeclared named volume in {v}"


def _instructions(text: str) -> list[tuple[str, str]]:
    """Dockerfile instructions ``(KEYWORD, arguments)``, continuation lines joined, comments dropped."""
    lines = [ln for ln in text.splitlines() if not ln.lstrip().startswith("#")]
    joined = re.sub(r"\\\n", " ", "\n".join(lines))
    out = []
    for ln in joined.splitlines():
        if ln.strip():
            kw, _, rest = ln.strip().partition(" ")
            out.append((kw.upper(), rest.strip()))
    return out


def test_dockerfile_installs_the_package_as_the_readme_does():
    ins = _instructions(DOCKERFILE.read_text())
    assert ins[0] == ("FROM", "python:3.11-slim")
    runs = " && ".join(a for k, a in ins if k == "RUN")
    assert re.search(r"\bpip install \.(\s|$)", runs), "pip install . (the README's install)"
    assert "pip install ." in (ROOT / "README.md").read_text()
    # Everything the build needs is in the image before `pip install .`: pyproject, the readme it
    # names, and every package its setuptools configuration includes.
    py = tomllib.loads((ROOT / "pyproject.toml").read_text())
    packages = [p.rstrip("*") for p in py["tool"]["setuptools"]["packages"]["find"]["include"]]
    i_pip = next(i for i, (k, a) in enumerate(ins) if k == "RUN" and "pip install ." in a)
    copied = set()
    for k, a in ins[:i_pip]:
        if k == "COPY":
            *srcs, _dst = a.split()
            copied.update(s.rstrip("/") for s in srcs if not s.startswith("--"))
    assert {"pyproject.toml", py["project"]["readme"], *packages} <= copied, copied
    for p in packages:
        assert (ROOT / p / "__init__.py").exists()
    # The entry points the compose file runs are in those packages.
    for module in [*SITL_MODULES.values(), *TOOL_MODULES.values()]:
        assert module.split(".")[0] in packages
    # A non-root user runs the services.
    users = [a for k, a in ins if k == "USER"]
    assert users and users[-1] not in ("root", "0") and not users[-1].startswith("0:")
    i_user = max(i for i, (k, _a) in enumerate(ins) if k == "USER")
    assert i_user > i_pip


def test_dockerignore_keeps_what_the_image_copies():
    ignored = [ln.strip() for ln in (ROOT / ".dockerignore").read_text().splitlines()
               if ln.strip() and not ln.startswith("#")]
    copied = ["pyproject.toml", "README.md", "cotrack", "sim_bridge", "uav_agent", "gcs", "missions"]
    assert not set(ignored) & set(copied)


def test_readme_says_how_to_run_it_with_docker():
    text = (ROOT / "README.md").read_text()
    section = text[text.index("## Docker"):]
    assert "docker compose up --build" in section
    assert "14550" in section and "QGroundControl" in section and "mavproxy.py" in section
