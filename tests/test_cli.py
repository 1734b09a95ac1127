"""The command line: every subcommand explains itself, errors are one line with exit code 2."""

import json
import os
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


@pytest.mark.parametrize("argv, flag, valid", [
    (["bench", "mission", "--speedups", "2,4"], "--speedups", "--scenario, --runs, --duration"),
    (["bench", "world", "--runs", "5"], "--runs", "--scenario"),
    (["bench", "channel", "--duration", "10"], "--duration", "--scenario"),
    (["bench", "mission", "--figures", "x"], "--figures", "--scenario, --runs, --duration"),
])
def test_bench_refuses_options_its_benchmark_does_not_take(argv, flag, valid, capsys):
    """One line naming the option and the benchmark's own options, exit 2, before anything runs."""
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert f"{flag} does not apply to `cotrack bench {argv[1]}` (its options: {valid})" in err
    assert len(err.strip().splitlines()) == 1


@pytest.mark.parametrize("flag, value", [("--runs", "0"), ("--runs", "-1"), ("--duration", "0"),
                                         ("--duration", "nan")])
def test_bench_counts_and_durations_are_positive(flag, value, capsys):
    with pytest.raises(SystemExit) as exc:
        main(["bench", "mission", flag, value])
    assert exc.value.code == 2 and flag in capsys.readouterr().err


def test_version_and_scenarios_listing(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["--version"])
    assert exc.value.code == 0 and capsys.readouterr().out.startswith("cotrack ")
    assert main(["scenarios"]) == 0
    out = capsys.readouterr().out
    assert "1 UAV " in out and "1 target " in out and "1 UAVs" not in out and "1 targets" not in out


def test_bench_json_says_what_it_was_measured_on(capsys):
    """Every benchmark's JSON carries the CPU and the BLAS kernels beside the core count."""
    assert main(["bench", "channel", "--json"]) == 0
    obj = json.loads(capsys.readouterr().out)
    env = obj["environment"]
    assert obj["cores"] >= 1 and env["cpu"] and env["python"].count(".") == 2
    assert env["blas"] and all(b["library"] and b["kernel"] for b in env["blas"])
    # and the host's speed around the run, so wall figures from other hours or machines can be scaled
    ref = env["reference_loop_s"]
    assert 0.0 < ref["before"] < 30.0 and 0.0 < ref["after"] < 30.0


def test_reference_loop_scales_with_its_work_and_is_reported():
    """The reference loop times real work (10x the steps take several times longer), and a
    report's environment line states both figures."""
    from missions.environment import environment_line, reference_loop_s

    short, long = reference_loop_s(3, 100_000), reference_loop_s(3, 1_000_000)
    assert long > 4.0 * short > 0.0
    line = environment_line({"python": "3.11.7", "packages": {"numpy": "2.4.6"}, "blas": [], "cpu": "X",
                             "reference_loop_s": {"before": 0.271, "after": 0.305}})
    assert "0.271 s before and 0.305 s after" in line
    assert "host speed" not in environment_line({"python": "3.11.7", "packages": {}, "blas": [], "cpu": "X"})


def test_code_identity_without_git_and_in_the_report_line(monkeypatch):
    """Without git (or outside a checkout) the commit is None, never an error; the report line
    names the commit even when the version is unknown, says when changes could not be told, and
    names the tree at a sweep's end when it differs from the one its missions ran."""
    from missions import environment

    def no_git(*args, **kwargs):
        raise FileNotFoundError("git")

    monkeypatch.setattr(environment.subprocess, "run", no_git)
    code = environment.describe_code()
    assert code["commit"] is None and code["modified"] is None
    base = {"python": "3.11.7", "packages": {}, "blas": [], "cpu": "X"}
    line = environment.environment_line({**base, "code": {"version": None, "commit": "0123456789abcdef",
                                                          "modified": None}})
    assert "cotrack (version unknown) at commit 0123456789ab (changes unknown)" in line
    line = environment.environment_line({**base, "code": {"version": "0.1.0", "commit": "a" * 40, "modified": False},
                                         "code_at_finish": {"version": "0.1.0", "commit": "b" * 40, "modified": True}})
    assert line.endswith(f"cotrack 0.1.0 at commit {'a' * 12}; at its end the tree was at commit {'b' * 12} "
                         "with uncommitted changes")


@pytest.mark.parametrize("argv, says", [(["--duration", "-5"], "cotrack run: error: --duration (mission.duration_s): must be >= 0.1"),
                                        (["--seed", "-1"], "cotrack run: error: --seed (mission.seed): must be >= 0")])
def test_run_names_the_flag_of_a_bad_value(argv, says, capsys, tmp_path):
    assert main(["run", "urban-2x3", "--out", str(tmp_path / "r"), *argv]) == 2
    err = capsys.readouterr().err
    assert err.strip().startswith(says) and len(err.strip().splitlines()) == 1
    # the launcher of the SITL names it the same way (it said "<override>")
    assert main(["sitl", "urban-2x3", "--out", str(tmp_path / "s"), *argv]) == 2
    err = capsys.readouterr().err
    assert says.replace("cotrack run:", "cotrack sitl:") in err and "<override>" not in err
    assert not (tmp_path / "r").exists()  # refused before anything was made


def test_run_refuses_an_unusable_output_place_before_the_mission(capsys, tmp_path):
    blocker = tmp_path / "a-file"
    blocker.write_text("x")
    for out in (blocker, blocker / "run"):
        assert main(["run", "demo", "--out", str(out), "--duration", "1", "--quiet"]) == 2
        err = capsys.readouterr().err.strip()
        assert err.startswith(f"cotrack run: error: cannot use the output directory {out}:") and "\n" not in err
    assert blocker.read_text() == "x"


def test_run_without_figures_does_not_claim_them(capsys, tmp_path):
    assert main(["run", "demo", "--duration", "2", "--no-figures", "--out", str(tmp_path / "r")]) == 0
    out = capsys.readouterr().out
    assert f"summary, trace in {tmp_path / 'r'}/" in out and "and figures" not in out


def test_scenario_show_prints_toml_that_loads_back_as_the_same_scenario(capsys, tmp_path):
    from cotrack.config import config_sha256, load_scenario, preset_names

    for name in preset_names():
        assert main(["scenario", "show", name]) == 0
        f = tmp_path / f"{name}.toml"
        f.write_text(capsys.readouterr().out)
        assert config_sha256(load_scenario(str(f))) == config_sha256(load_scenario(name)), name
    odd = tmp_path / "odd.toml"  # characters JSON writes in ways TOML refuses
    odd.write_text('base = "demo"\ndescription = "plane \U0001F6E9 \\u007f tab\\t quote\\" done"\n',
                   encoding="utf-8")
    assert main(["scenario", "show", str(odd)]) == 0
    back = tmp_path / "back.toml"
    back.write_text(capsys.readouterr().out, encoding="utf-8")
    assert load_scenario(str(back)).description == load_scenario(str(odd)).description
    assert "\U0001F6E9" in load_scenario(str(back)).description


def test_a_benchmark_module_run_directly_is_the_cli_command():
    """`python -m missions.benchmarks.planner --help` shows the options (it used to start the benchmark)."""
    r = subprocess.run([sys.executable, "-m", "missions.benchmarks.planner", "--help"], capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 0 and r.stdout.startswith("usage: cotrack bench") and "--runs" in r.stdout


@pytest.mark.parametrize("argv", [["run", "urban-2x3", "--duration", "5"],
                                  ["sitl", "urban-2x3", "--duration", "5", "--base-port", "0", "--no-forward"],
                                  ["sweep", "scenario-1", "--runs", "1", "--duration", "5", "--workers", "1"]])
def test_an_output_folder_held_by_another_run_is_refused_with_exit_2(argv, tmp_path):
    """Two runs into one folder overwrote each other's logs and tlogs and each reported the other's summary
    (QA): a folder another live process holds is refused in one line, before anything in it is touched."""
    from cotrack.files import claim_output_dir

    out = tmp_path / "busy"
    out.mkdir()
    (out / "summary.json").write_text('{"mine": true}\n')
    with claim_output_dir(out, "test"):
        r = subprocess.run([sys.executable, "-m", "missions.cli", *argv, "--out", str(out)], capture_output=True,
                           text=True, timeout=120)
    assert r.returncode == 2, r.stderr
    assert f"{out}: in use by test (pid {os.getpid()})" in r.stderr and "Traceback" not in r.stderr
    assert (out / "summary.json").read_text() == '{"mine": true}\n'
    with claim_output_dir(out, "test"):  # the refused command held nothing
        pass


@pytest.mark.parametrize("argv", [["run", "urban-2x3", "--duration", "5"],
                                  ["sitl", "urban-2x3", "--duration", "5", "--base-port", "0", "--no-forward"]])
def test_a_folder_where_the_summary_goes_is_refused_before_the_mission(argv, tmp_path):
    """The summary is written last: a folder standing where it goes would fail only after the whole mission."""
    out = tmp_path / "out"
    (out / "summary.json").mkdir(parents=True)
    r = subprocess.run([sys.executable, "-m", "missions.cli", *argv, "--out", str(out)], capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 2, r.stderr
    assert f"cannot write {out / 'summary.json'}: Is a directory" in r.stderr and "Traceback" not in r.stderr
    assert sorted(p.name for p in out.iterdir()) == ["summary.json"]  # nothing started, nothing written


@pytest.mark.parametrize("name", ["station_journal.csv", "uav_agent.2.stats.json", "gcs.log", "sim_bridge.tlog"])
def test_sitl_refuses_a_folder_where_one_of_its_files_goes(name, tmp_path):
    """A folder at the journal's or a child's status/stats name raised IsADirectoryError (exit 1, a traceback);
    at a log's or tlog's it failed inside the child's start."""
    out = tmp_path / "out"
    (out / name).mkdir(parents=True)
    r = subprocess.run([sys.executable, "-m", "missions.cli", "sitl", "urban-2x3", "--duration", "5",
                        "--base-port", "0", "--no-forward", "--out", str(out)], capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 2, r.stderr
    assert r.stderr.strip() == f"cotrack sitl: error: cannot write {out / name}: Is a directory", r.stderr


@pytest.mark.parametrize("flag, value, says", [("--restart-delay", "nan", "--restart-delay must be finite"),
                                               ("--restart-delay", "-1", "--restart-delay must be finite"),
                                               ("--max-restarts", "-1", "--max-restarts must not be negative")])
def test_sitl_refuses_restart_settings_it_cannot_keep(flag, value, says, capsys, tmp_path):
    """--restart-delay nan passed the 'not negative' check, and a dead child then never came back."""
    assert main(["sitl", "urban-2x3", "--restart", flag, value, "--out", str(tmp_path / "s")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"cotrack sitl: error: {says}") and f"(got {float(value) if 'delay' in flag else value})" \
        in err, err
    assert not (tmp_path / "s").exists()


def test_sitl_refuses_restart_settings_without_restart(capsys, tmp_path):
    """--max-restarts or --restart-delay alone changed nothing: a forgotten --restart went unnoticed (QA)."""
    for extra, says in ((["--max-restarts", "5"], "--max-restarts goes with --restart"),
                        (["--restart-delay", "2", "--max-restarts", "1"], "--max-restarts and --restart-delay go "
                                                                         "with --restart")):
        assert main(["sitl", "urban-2x3", *extra, "--out", str(tmp_path / "s")]) == 2
        assert capsys.readouterr().err.strip() == f"cotrack sitl: error: {says}"
    assert not (tmp_path / "s").exists()


@pytest.mark.parametrize("argv, says", [
    (["keygen", ""], "cotrack keygen: error: no key file named"),
    (["mavlink", "install-dialect", "--dir", ""], "cotrack mavlink install-dialect: error: --dir names no folder"),
    *[(argv, f"cotrack {argv[0]}: error: argument {flag}: an empty path names no file or folder")
      for argv, flag in ((["run", "demo", "--out", ""], "--out"), (["demo", "--out", ""], "--out"),
                         (["replay", ""], "dir"), (["sweep", "scenario-1", "--out", ""], "--out"),
                         (["sitl", "urban-2x3", "--out", ""], "--out"), (["bench", "world", "--figures", ""],
                                                                         "--figures"),
                         # an unset "$KEY" ran the SITL unsigned, silently (review)
                         (["sitl", "urban-2x3", "--signing-key", ""], "--signing-key"),
                         (["fuzz", "cores", "--signing-key", ""], "--signing-key"))],
])
def test_an_empty_file_or_folder_name_is_refused(argv, says, capsys, tmp_path, monkeypatch):
    """keygen "" said ': exists'; install-dialect --dir "" installed into the working directory; run, demo,
    sweep and sitl --out "" (an unset "$OUT") wrote into their default folders, replay "" read the working one."""
    monkeypatch.chdir(tmp_path)
    try:
        code = main(argv)
    except SystemExit as exc:  # argparse's own refusal
        code = exc.code
    assert code == 2
    err = capsys.readouterr().err
    assert says in err and not list(tmp_path.iterdir()), err


def test_install_dialect_into_a_file_says_not_a_directory(capsys, tmp_path):
    (tmp_path / "f").write_text("x")
    for d in (tmp_path / "f", tmp_path / "f" / "sub"):
        assert main(["mavlink", "install-dialect", "--dir", str(d)]) == 2
        assert capsys.readouterr().err.strip() == \
            f"cotrack mavlink install-dialect: error: cannot install the dialect into {d}: Not a directory"


def test_ctrl_c_while_the_commands_load_is_an_interrupt_not_a_traceback(capsys, monkeypatch):
    from missions import cli

    def interrupted() -> None:
        raise KeyboardInterrupt

    monkeypatch.setattr(cli, "build_parser", interrupted)
    assert cli.main(["run", "demo"]) == 130
    assert capsys.readouterr().err == "cotrack: interrupted\n"


def test_replay_of_a_folder_that_is_not_there_says_so(capsys, tmp_path):
    """It named DIR/estimator.json as missing, as if DIR were a run's folder short of its record (QA)."""
    (tmp_path / "f").write_text("x")
    for d, why in ((tmp_path / "nope", "no such folder"), (tmp_path / "f", "not a folder")):
        assert main(["replay", str(d)]) == 2
        err = capsys.readouterr().err.strip()
        assert err.startswith(f"cotrack replay: error: {d}: {why} (replay reads the output directory"), err


def test_replay_of_a_stopped_sitl_run_says_why_it_has_no_record(capsys, tmp_path):
    """A SITL run stopped by Ctrl-C has a summary but no filter record: said so, not "is DIR a run's folder?" (QA)."""
    d = tmp_path / "sitl"
    d.mkdir()
    (d / "summary.json").write_text(json.dumps({"success": None, "sitl": {"complete": False}}))
    assert main(["replay", str(d)]) == 2
    err = capsys.readouterr().err
    assert "stopped before the ground station wrote its filter record" in err and "station_journal.csv" in err, err


def test_sitl_refuses_a_forward_into_its_own_port_plan(capsys, tmp_path):
    """--forward 127.0.0.1:B+1 sent vehicle telemetry into vehicle 1's port, silently (QA)."""
    for host, port in (("127.0.0.1", 23001), ("127.0.0.1", 23000), ("127.0.0.1", 23099), ("0.0.0.0", 23001),
                       ("127.1", 23002), ("localhost", 23001)):
        assert main(["sitl", "urban-2x3", "--base-port", "23000", "--forward", f"{host}:{port}", "--out",
                     str(tmp_path / "s")]) == 2
        err = capsys.readouterr().err.strip()
        assert err.startswith(f"cotrack sitl: error: --forward {host}:{port} is a port of this SITL (base "
                              f"23000: 23000, 23001-23002 and 23099 are bound)"), err
    assert not (tmp_path / "s").exists()
