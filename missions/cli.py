"""The ``cotrack`` command line.

Every subcommand has ``--help``. Errors a user can fix (a bad scenario
value, a missing file, a port in use) print one line on stderr and exit
with code 2; nothing prints a traceback for them.
"""

from __future__ import annotations

import argparse
import errno
import json
import math
import os
import sys
from collections.abc import Callable, Sequence
from typing import Any

from cotrack.argtypes import path_arg, positive_float, positive_int
from cotrack.config import ConfigError
from cotrack.files import is_disk_full, json_default, os_error_text

EXIT_USAGE = 2


class UserError(Exception):
    """An error the user can fix; printed as one line, exit code 2."""


# ------------------------------------------------------------------ helpers


def _print_json(obj: Any) -> None:
    print(json.dumps(obj, indent=2, sort_keys=False, default=json_default))


#: The common run options and the dotted scenario keys they set.
RUN_OPTION_KEYS = {"seed": ("--seed", "mission.seed"), "objective": ("--objective", "planner.objective"),
                   "comm_aware": ("--comm-aware", "planner.comm_aware"),
                   "duration": ("--duration", "mission.duration_s")}


def _scenario_overrides(args: argparse.Namespace) -> dict[str, Any]:
    """Map the common run options onto dotted scenario keys."""
    return {key: getattr(args, name) for name, (_, key) in RUN_OPTION_KEYS.items()
            if getattr(args, name, None) is not None}


def _load_for_run(args: argparse.Namespace) -> Any:
    """The scenario with the run options applied; a bad option value is reported by its flag."""
    from cotrack.config import ConfigError, flag_message, load_scenario

    try:
        return load_scenario(args.scenario, _scenario_overrides(args))
    except ConfigError as exc:
        raise UserError(flag_message(exc, {key: flag for flag, key in RUN_OPTION_KEYS.values()})) from None


def _add_run_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--seed", type=int, help="mission seed (default: the scenario's)")
    p.add_argument("--objective", choices=("j1", "j1+j2"), help="planner objective (default: the scenario's)")
    p.add_argument("--comm-aware", dest="comm_aware", action=argparse.BooleanOptionalAction, default=None,
                   help="communication awareness on or off (default: the scenario's): the planner weighs "
                        "information by beta (thesis eq 47) and, on a lossy radio, spare UAVs may take relay "
                        "roles (planner.relays_max, not in the thesis; 0 leaves beta alone)")
    p.add_argument("--duration", type=float, help="mission length in simulated seconds, a whole number of "
                                                  "camera frames (default: the scenario's)")


# ------------------------------------------------------------------ commands


def cmd_scenarios(args: argparse.Namespace) -> int:
    from cotrack.config import load_scenario, preset_names
    from missions.text import plural

    rows = []
    for name in preset_names():
        s = load_scenario(name)
        rows.append((name, plural(s.uavs.count, "UAV"), plural(s.targets.count, "target"),
                     f"{s.mission.duration_s:g} s", s.description))
    widths = [max(len(r[i]) for r in rows) for i in range(4)]
    for r in rows:
        print("  ".join(c.ljust(w) for c, w in zip(r, widths)) + "  " + r[4])
    return 0


def cmd_scenario_show(args: argparse.Namespace) -> int:
    from cotrack.config import config_sha256, load_scenario, scenario_to_dict

    s = load_scenario(args.name)
    data = scenario_to_dict(s)
    if args.json:
        _print_json({**data, "config_sha256": config_sha256(s)})
        return 0
    print(scenario_toml(data), end="")
    print(f"# config_sha256 = {config_sha256(s)}")
    return 0


def scenario_toml(data: dict[str, Any]) -> str:
    """A resolved scenario as a TOML file that loads back to the same scenario.

    TOML has no null: a value that is none is written as a comment (a key left
    out is none, its default).
    """
    def value(v: Any) -> str:
        # JSON is TOML for these values, but for two characters: a character beyond the BMP is
        # escaped as a surrogate pair (TOML refuses those), and DEL is left raw (TOML refuses it).
        return json.dumps(v, ensure_ascii=False).replace("\x7f", "\\u007f")

    def line(k: str, v: Any) -> str:
        return f"# {k}: none (left out)\n" if v is None else f"{k} = {value(v)}\n"

    top = [line(k, v) for k, v in data.items() if not isinstance(v, dict)]
    tables = [f"[{t}]\n" + "".join(line(k, v) for k, v in vals.items()) + "\n"
              for t, vals in data.items() if isinstance(vals, dict)]
    return "".join(top) + ("\n" if top else "") + "".join(tables)


def _speedup_list(text: str) -> tuple[float, ...]:
    """``--speedups``: comma-separated positive finite numbers, strictly ascending."""
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a comma-separated list of numbers: {text!r}") from None
    if not values or not all(math.isfinite(v) and v > 0 for v in values):
        raise argparse.ArgumentTypeError(f"speedups must be positive and finite: {text!r}")
    if any(b <= a for a, b in zip(values, values[1:])):
        raise argparse.ArgumentTypeError(f"speedups must be strictly ascending: {text!r}")
    return values


#: ``cotrack bench`` option -> the benchmark's ``run()`` parameter it sets.
BENCH_OPTIONS = {"--scenario": "scenario", "--figures": "figures", "--runs": "runs", "--duration": "duration",
                 "--speedups": "speedups", "--plan-inline": "plan_inline"}


def cmd_bench(args: argparse.Namespace) -> int:
    import importlib
    import inspect

    topic = args.topic
    mod = importlib.import_module(f"missions.benchmarks.{topic}")
    takes = inspect.signature(mod.run).parameters
    options: dict[str, Any] = {}
    for flag, name in BENCH_OPTIONS.items():
        value = getattr(args, name)
        if value is None:
            continue
        if name not in takes:  # one line, not the TypeError of run(): say which options this one has
            valid = [f for f, n in BENCH_OPTIONS.items() if n in takes]
            raise UserError(f"{flag} does not apply to `cotrack bench {topic}` "
                            f"(its options: {', '.join(valid) if valid else 'none'})")
        options[name] = value
    if "figures" in options:  # refused before the benchmark runs, not after it (as `cotrack run`'s --out)
        from cotrack.files import output_dir_refusal

        why = output_dir_refusal(options["figures"], "figures directory")
        if why:
            raise UserError(why)
    from missions.environment import describe_environment, reference_loop_s
    from missions.sweep import SweepError

    before = reference_loop_s()
    try:
        result = mod.run(**options)
    except SweepError as exc:  # `bench sweep`: a name that is no sweep, a --figures folder of another sweep
        raise UserError(str(exc)) from None
    # what the figures were measured on: CPU, BLAS kernels, and the host's speed around the run
    result["environment"] = {**describe_environment(),
                             "reference_loop_s": {"before": before, "after": reference_loop_s()}}
    if args.json:
        _print_json(result)
    else:
        for k, v in result.items():
            print(f"{k:24s} {json.dumps(v, default=json_default)}")
    return 0


def cmd_install_dialect(args: argparse.Namespace) -> int:
    from cotrack.files import file_in_the_way
    from cotrack.mavlink.dialect import install_dialect, pymavlink_dialects_dir

    if args.dir is not None and not args.dir.strip():  # "" installed into the working directory
        raise UserError("--dir names no folder (leave it out for pymavlink's dialects folder)")
    if args.dir and file_in_the_way(args.dir) is not None:  # it said "File exists"
        raise UserError(f"cannot install the dialect into {args.dir}: {os.strerror(errno.ENOTDIR)}")
    try:
        path = install_dialect(args.dir)
    except OSError as exc:  # the OSError names a temporary file of the atomic copy: say the directory
        raise UserError(f"cannot install the dialect into {args.dir or 'pymavlink dialects/v20'}: "
                        f"{exc.strerror or exc}") from None
    home = pymavlink_dialects_dir()
    if path.parent.resolve() == home.resolve():
        print(f"installed {path}: use `mavlogdump.py --dialect cotrack` and `mavproxy.py --dialect cotrack`")
    else:  # pymavlink's tools import dialects from their own package only
        print(f"installed {path}; pymavlink's tools load dialects from {home} only: copy "
              f"{path.name} there (or run this command without --dir) for `mavlogdump.py --dialect cotrack`, "
              f"or import it from {path.parent} in your own code (sys.path)")
    return 0


def cmd_keygen(args: argparse.Namespace) -> int:
    from cotrack.mavlink.codec import write_signing_key

    if not args.file.strip():
        raise UserError("no key file named (cotrack keygen FILE)")
    try:
        path = write_signing_key(args.file, overwrite=args.force)
    except FileExistsError:
        raise UserError(f"{args.file}: exists (use --force to replace it)") from None
    except OSError as exc:
        raise UserError(f"{args.file}: cannot write: {exc.strerror}") from None
    print(f"wrote a MAVLink 2 signing key to {path} (mode 0600); pass it with --signing-key {path}")
    return 0


BENCH_TOPICS = ("world", "channel", "estimator", "planner", "mission", "sweep", "sitl")


def _print_summary(summary: dict[str, Any], out: str | None, no_figures: bool = False) -> None:
    ok = "SUCCESS" if summary["success"] else f"FAILURE at {summary['failure_time_s']} s"
    print(f"{summary['scenario']} seed {summary['seed']}: {ok}")
    print(f"  max uncertainty {summary['max_uncertainty_m']:.1f} m, RMSE {summary['rmse_m']:.1f} m, "
          f"NEES {summary['nees_mean']:.2f}" if summary["rmse_m"] is not None else "  no estimate scored")
    if summary.get("bearings_fused") == 0 and summary["rmse_m"] is not None:
        from missions.text import PRIORS_ONLY

        print(PRIORS_ONLY)
    lp = summary["link_probability"]
    if lp:
        print("  link probability to the ground station: "
              + ", ".join(f"UAV {u} {p:.2f}" for u, p in lp.items() if p is not None))
    print(f"  cumulative FIM trace {summary['fim_trace_cumulative']:.4g}, planner median "
          f"{summary['planner_ms']['median'] or 0:.2f} ms, {summary['sim_s']:g} s simulated in "
          f"{summary['wall_s']:.1f} s")
    if out:
        print(f"  summary, trace{'' if no_figures else ' and figures'} in {out}/")


def cmd_run(args: argparse.Namespace) -> int:
    from cotrack.files import RUN_OUTPUTS, DirectoryBusy, os_error_text, output_dir_refusal
    from missions.interrupts import exit_code, sigterm_as_interrupt, stopped_by
    from missions.runner import run_mission

    s = _load_for_run(args)
    out = args.out or f"out/{s.name}"
    why = output_dir_refusal(out, files=("trace.csv", *RUN_OUTPUTS))
    if why:  # refused before the mission, like a bad option (exit 2)
        raise UserError(why)
    try:
        with sigterm_as_interrupt():  # SIGTERM like Ctrl-C: the trace keeps every row up to the stop
            summary = run_mission(s, out, progress=not args.quiet and sys.stderr.isatty(),
                                  figures=not args.no_figures, holder=_prog(args))
    except DirectoryBusy as exc:  # another run writes there: refused like a bad option (exit 2)
        raise UserError(os_error_text(exc)) from None
    except KeyboardInterrupt as exc:
        print(f"cotrack: {stopped_by(exc)}; the trace up to there is in {out}/trace.csv", file=sys.stderr)
        return exit_code(exc)
    if args.json:
        _print_json(summary)
    elif not args.quiet:
        _print_summary(summary, out, no_figures=args.no_figures)
    return 0


def cmd_demo(args: argparse.Namespace) -> int:
    args.scenario = "demo"
    for k in ("seed", "objective", "comm_aware", "duration"):
        setattr(args, k, None)
    args.no_figures = False
    return cmd_run(args)


def cmd_replay(args: argparse.Namespace) -> int:
    from missions.replay import replay_dir, replay_line

    try:
        result = replay_dir(args.dir)
    except (FileNotFoundError, ValueError) as exc:
        raise UserError(str(exc)) from None
    if args.json:
        _print_json(result)
    else:
        print(replay_line(args.dir, result))
    return 0 if result["match"] else 1


# ------------------------------------------------------------------ parser


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("cotrack")
    except PackageNotFoundError:  # run from a source tree that was never installed
        return "(not installed)"


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="cotrack",
        description="Communication-aware cooperative multi-target tracking with fixed-wing UAVs "
                    "and gimbaled cameras (J. Oh, master's thesis, 2021), as a MAVLink SITL system.",
    )
    parser.add_argument("--version", action="version", version=f"cotrack {_version()}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)

    p = sub.add_parser("scenarios", help="list the embedded scenario presets",
                       description="List the embedded scenario presets.")
    p.set_defaults(func=cmd_scenarios)

    p = sub.add_parser("scenario", help="inspect a scenario", description="Inspect a scenario.")
    ssub = p.add_subparsers(dest="scenario_command", metavar="ACTION", required=True)
    q = ssub.add_parser("show", help="print the resolved configuration of a preset or TOML file",
                        description="Print the resolved configuration (defaults filled in, validated).")
    q.add_argument("name", help="preset name or path of a scenario .toml file")
    q.add_argument("--json", action="store_true", help="print JSON instead of TOML (the TOML loads back as the same scenario)")
    q.set_defaults(func=cmd_scenario_show)

    p = sub.add_parser("demo", help="run the embedded default mission (2 UAVs, 3 targets, lossy radio)",
                       description="Run the embedded default scenario in-process and write its summary, "
                                   "trace and figures (default out/demo/).")
    p.add_argument("--out", metavar="DIR", type=path_arg, help="output directory (default out/demo)")
    p.add_argument("--quiet", action="store_true", help="print nothing on success")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.set_defaults(func=cmd_demo)

    p = sub.add_parser("run", help="run one in-process mission",
                       description="Run one mission in-process (all services over the in-memory bus) and "
                                   "write DIR/summary.json, DIR/trace.csv, the filter record and figures.")
    p.add_argument("scenario", help="preset name or path of a scenario .toml file")
    _add_run_options(p)
    p.add_argument("--out", metavar="DIR", type=path_arg, help="output directory (default out/<scenario>)")
    p.add_argument("--quiet", action="store_true", help="no progress bar, print nothing on success")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    p.set_defaults(func=cmd_run)

    p = sub.add_parser("replay", help="re-run the ground station's filter from a run's record",
                       description="Re-run the ground station's filter from the bearings recorded in DIR "
                                   "and check it reproduces the recorded estimates (exit 1 if not).")
    p.add_argument("dir", type=path_arg, help="output directory of `cotrack run` or `cotrack sitl`")
    p.add_argument("--json", action="store_true", help="print the comparison as one JSON object")
    p.set_defaults(func=cmd_replay)

    from missions import sitl  # its default speedups for the help; it registers its subcommand below

    p = sub.add_parser("bench", help="run a performance benchmark",
                       description="Run a benchmark and print its figures (always with the core count).")
    p.add_argument("topic", choices=BENCH_TOPICS, help="what to measure")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--scenario", help="scenario preset or file (where the benchmark takes one); sweep: the "
                                      "sweep's name (scenario-1, scenario-2)")
    p.add_argument("--figures", metavar="DIR", type=path_arg, help="also write figures into DIR (estimator, sweep)")
    p.add_argument("--runs", type=positive_int, help="estimator, planner, sweep: Monte Carlo runs (the estimator's "
                                                        "q studies take at most 10); mission: repeats, the "
                                                        "fastest reported")
    p.add_argument("--duration", type=positive_float, help="simulated seconds (mission, sweep; sitl: per "
                                                           "speedup)")
    p.add_argument("--speedups", type=_speedup_list, metavar="S,S,...",
                   help="speedups to try, ascending (sitl; default "
                        f"{','.join(f'{v:g}' for v in sitl.BENCH_SPEEDUPS)})")
    p.add_argument("--plan-inline", action="store_const", const=True, default=None,
                   help="sitl: the agents plan inside their ticks instead of on their planner threads "
                        "(to compare the two)")
    p.set_defaults(func=cmd_bench)

    # Subcommands that live beside the code they drive.
    from gcs import monitor
    from missions import fuzz, sweep

    sitl.register(sub)
    sweep.register(sub)
    monitor.register(sub)
    fuzz.register(sub)

    p = sub.add_parser("keygen", help="write a new MAVLink 2 signing key file",
                       description="Write a random 32-byte MAVLink 2 signing key (64 hex digits) to FILE, "
                                   "readable by its owner only (mode 0600).")
    p.add_argument("file", help="key file to create")
    p.add_argument("--force", action="store_true", help="replace an existing file")
    p.set_defaults(func=cmd_keygen)

    p = sub.add_parser("mavlink", help="MAVLink tooling", description="MAVLink tooling.")
    msub = p.add_subparsers(dest="mavlink_command", metavar="ACTION", required=True)
    q = msub.add_parser("install-dialect", help="make mavlogdump.py and MAVProxy decode cotrack messages",
                        description="Install the generated cotrack dialect module (cotrack.py) and its "
                                    "cotrack.xml into pymavlink's dialects/v20 folder (or DIR), with the XMLs "
                                    "it includes (common.xml, standard.xml, minimal.xml) where the folder "
                                    "lacks them, so `--dialect cotrack` works in mavlogdump.py and MAVProxy.")
    q.add_argument("--dir", help="destination folder (default: pymavlink's installed dialects/v20)")
    q.set_defaults(func=cmd_install_dialect)

    return parser


def _prog(args: argparse.Namespace) -> str:
    """The command as argparse names it in its own errors (``cotrack run``, ``cotrack scenario show``)."""
    words = [getattr(args, k, None) for k in ("command", "scenario_command", "mavlink_command")]
    return " ".join(["cotrack", *filter(None, words)])


def main(argv: Sequence[str] | None = None) -> int:
    try:  # the subcommands' imports take a moment: Ctrl-C there is an interrupt too, not a traceback
        parser = build_parser()
        args = parser.parse_args(argv)
    except KeyboardInterrupt:
        print("cotrack: interrupted", file=sys.stderr)
        return 130
    func: Callable[[argparse.Namespace], int] = args.func
    prog = _prog(args)  # every error line starts as argparse's do: "cotrack run: error: ..."
    try:
        return func(args)
    except (ConfigError, UserError) as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print("cotrack: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        # Output piped into `head` and closed: not an error of ours.
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0
    except OSError as exc:
        # An output that cannot be written (a full disk, a read-only place, a file where a folder
        # should be): one line naming it. Any other OSError is a bug to see with its traceback.
        if exc.filename is None and not is_disk_full(exc):
            raise
        print(f"{prog}: error: {os_error_text(exc)}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
