"""The command line: every subcommand explains itself, errors are one line with exit code 2."""

import json
import stat
import subprocess
import sys

import pytest

from missions.cli import build_parser, main


def _subcommands() -> list[list[str]]:
    parser = build_parser()
    sub = next(a for a in parser._actions if a.__class__.__name__ == "_SubParsersAction")
    out = []
    for name, p in sub.choices.items():
        out.append([name])
        for a in p._actions:
            if a.__class__.__name__ == "_SubParsersAction":
                out += [[name, child] for child in a.choices]
    return out


@pytest.mark.parametrize("words", _subcommands(), ids=" ".join)
def test_every_subcommand_has_help(words, capsys):
    with pytest.raises(SystemExit) as exc:
        main([*words, "--help"])
    assert exc.value.code == 0
    text = capsys.readouterr().out
    assert "usage:" in text and len(text.splitlines()) >= 3


def test_keygen_writes_a_private_key_and_never_overwrites(tmp_path, capsys):
    key = tmp_path / "link.key"
    assert main(["keygen", str(key)]) == 0
    mode = stat.S_IMODE(key.stat().st_mode)
    assert mode == 0o600
    hexkey = key.read_text().strip()
    assert len(bytes.fromhex(hexkey)) == 32
    assert main(["keygen", str(key)]) == 2
    assert key.read_text().strip() == hexkey
    assert main(["keygen", "--force", str(key)]) == 0
    assert key.read_text().strip() != hexkey


def test_scenario_show_json_round_trips(capsys):
    from cotrack.config import load_scenario, scenario_from_dict

    assert main(["scenario", "show", "relay-2x1", "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    sha = data.pop("config_sha256")
    assert scenario_from_dict(data) == load_scenario("relay-2x1")
    assert len(sha) == 64


def test_unknown_scenario_is_one_line_exit_2():
    r = subprocess.run([sys.executable, "-m", "missions.cli", "run", "no-such-thing"], capture_output=True,
                       text=True)
    assert r.returncode == 2
    assert r.stderr.count("\n") == 1 and "unknown preset" in r.stderr


def test_install_dialect_copies_module_and_xmls(tmp_path):
    from cotrack.mavlink.dialect import install_dialect

    target = tmp_path / "v20"
    path = install_dialect(target)
    assert path.exists() and (target / "cotrack.xml").exists() and (target / "common.xml").exists()


@pytest.mark.parametrize("value, why", [("2,x", "comma-separated"), ("4,2", "ascending"), ("0,2", "positive"),
                                        ("2,inf", "positive")])
def test_bench_speedups_are_checked(value, why, capsys):
    with pytest.raises(SystemExit) as exc:
        main(["bench", "sitl", "--speedups", value])
    assert exc.value.code == 2 and why in capsys.readouterr().err


def test_bench_speedups_only_for_sitl(capsys):
    assert main(["bench", "mission", "--speedups", "2,4"]) == 2
    assert "--speedups is for `cotrack bench sitl`" in capsys.readouterr().err


def test_bench_json_says_what_it_was_measured_on(capsys):
    """Every benchmark's JSON carries the CPU and the BLAS kernels beside the core count."""
    assert main(["bench", "channel", "--json"]) == 0
    obj = json.loads(capsys.readouterr().out)
    env = obj["environment"]
    assert obj["cores"] >= 1 and env["cpu"] and env["python"].count(".") == 2
    assert env["blas"] and all(b["library"] and b["kernel"] for b in env["blas"])
