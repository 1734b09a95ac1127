"""The ``cotrack`` command line.

Every subcommand has ``--help``. Errors a user can fix (a bad scenario
value, a missing file, a port in use) print one line on stderr and exit
with code 2; nothing prints a traceback for them.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
from collections.abc import Callable, Sequence
from typing import Any

from cotrack.config import ConfigError
from cotrack.files import is_disk_full, json_default, os_error_text

EXIT_USAGE = 2


class UserError(Exception):
    """An error the user can fix; printed as one line, exit code 2."""


# ------------------------------------------------------------------ helpers


def _print_json(obj: Any) -> None:
    print(json.dumps(obj, indent=2, sort_keys=False, default=json_default))


def _scenario_overrides(args: argparse.Namespace) -> dict[str, Any]:
    """Map the common run options onto dotted scenario keys."""
    over: dict[str, Any] = {}
    if getattr(args, "seed", None) is not None:
        over["mission.seed"] = args.seed
    if getattr(args, "objective", None) is not None:
        over["planner.objective"] = args.objective
    if getattr(args, "comm_aware", None) is not None:
        over["planner.comm_aware"] = args.comm_aware
    if getattr(args, "duration", None) is not None:
        over["mission.duration_s"] = args.duration
    return over


def _add_run_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--seed", type=int, help="mission seed (default: the scenario's)")
    p.add_argument("--objective", choices=("j1", "j1+j2"), help="planner objective (default: the scenario's)")
    p.add_argument("--comm-aware", dest="comm_aware", action=argparse.BooleanOptionalAction, default=None,
                   help="communication awareness (beta, thesis eq 47) on or off")
    p.add_argument("--duration", type=float, help="mission length in simulated seconds")


# ------------------------------------------------------------------ commands


def cmd_scenarios(args: argparse.Namespace) -> int:
    from cotrack.config import load_scenario, preset_names

    for name in preset_names():
        s = load_scenario(name)
        print(f"{name:12s} {s.uavs.count} UAVs, {s.targets.count} targets, "
              f"{s.mission.duration_s:g} s  {s.description}")
    return 0


def cmd_scenario_show(args: argparse.Namespace) -> int:
    from cotrack.config import config_sha256, load_scenario, scenario_to_dict

    s = load_scenario(args.name)
    data = scenario_to_dict(s)
    if args.json:
        _print_json({**data, "config_sha256": config_sha256(s)})
        return 0
    for table, values in data.items():
        if isinstance(values, dict):
            print(f"[{table}]")
            for k, v in values.items():
                print(f"{k} = {json.dumps(v)}")
            print()
        else:
            print(f"{table} = {json.dumps(values)}")
    print(f"# config_sha256 = {config_sha256(s)}")
    return 0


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


def cmd_bench(args: argparse.Namespace) -> int:
    import importlib

    topic = args.topic
    mod = importlib.import_module(f"missions.benchmarks.{topic}")
    options: dict[str, Any] = {}
    if args.scenario:
        options["scenario"] = args.scenario
    if args.figures:
        options["figures"] = args.figures
    if args.runs is not None:
        options["runs"] = args.runs
    if args.duration is not None:
        options["duration"] = args.duration
    if args.speedups is not None:
        if topic != "sitl":
            raise UserError("--speedups is for `cotrack bench sitl`")
        options["speedups"] = args.speedups
    result = mod.run(**options)
    from missions.environment import describe_environment

    result["environment"] = describe_environment()  # what the figures were measured on (CPU, BLAS kernels)
    if args.json:
        _print_json(result)
    else:
        for k, v in result.items():
            print(f"{k:24s} {json.dumps(v, default=json_default)}")
    return 0


def cmd_install_dialect(args: argparse.Namespace) -> int:
    from cotrack.mavlink.dialect import install_dialect

    try:
        path = install_dialect(args.dir)
    except OSError as exc:
        raise UserError(f"cannot install the dialect into {args.dir or 'pymavlink dialects/v20'}: {exc}") from None
    print(f"installed {path}: use `mavlogdump.py --dialect cotrack` and `mavproxy.py --dialect cotrack`")
    return 0


def cmd_keygen(args: argparse.Namespace) -> int:
    from cotrack.mavlink.codec import write_signing_key

    try:
        path = write_signing_key(args.file, overwrite=args.force)
    except FileExistsError:
        raise UserError(f"{args.file}: exists (use --force to replace it)") from None
    except OSError as exc:
        raise UserError(f"{args.file}: cannot write: {exc.strerror}") from None
    print(f"wrote a MAVLink 2 signing key to {path} (mode 0600); pass it with --signing-key {path}")
    return 0


BENCH_TOPICS = ("world", "channel", "estimator", "planner", "mission", "sweep", "sitl")


def _print_summary(summary: dict[str, Any], out: str | None) -> None:
    ok = "SUCCESS" if summary["success"] else f"FAILURE at {summary['failure_time_s']} s"
    print(f"{summary['scenario']} seed {summary['seed']}: {ok}")
    print(f"  max uncertainty {summary['max_uncertainty_m']:.1f} m, RMSE {summary['rmse_m']:.1f} m, "
          f"NEES {summary['nees_mean']:.2f}" if summary["rmse_m"] is not None else "  no estimate scored")
    lp = summary["link_probability"]
    if lp:
        print("  link probability to the ground station: "
              + ", ".join(f"UAV {u} {p:.2f}" for u, p in lp.items() if p is not None))
    print(f"  cumulative FIM trace {summary['fim_trace_cumulative']:.4g}, planner median "
          f"{summary['planner_ms']['median'] or 0:.2f} ms, {summary['sim_s']:g} s simulated in "
          f"{summary['wall_s']:.1f} s")
    if out:
        print(f"  summary, trace and figures in {out}/")


def cmd_run(args: argparse.Namespace) -> int:
    from cotrack.config import load_scenario
    from missions.interrupts import sigterm_as_interrupt
    from missions.runner import run_mission

    s = load_scenario(args.scenario, _scenario_overrides(args))
    out = args.out or f"out/{s.name}"
    try:
        with sigterm_as_interrupt():  # SIGTERM like Ctrl-C: the trace keeps every row up to the stop
            summary = run_mission(s, out, progress=not args.quiet and sys.stderr.isatty(),
                                  figures=not args.no_figures)
    except KeyboardInterrupt:
        print(f"cotrack: interrupted; the trace up to there is in {out}/trace.csv", file=sys.stderr)
        return 130
    if args.json:
        _print_json(summary)
    elif not args.quiet:
        _print_summary(summary, out)
    return 0


def cmd_demo(args: argparse.Namespace) -> int:
    args.scenario = "demo"
    for k in ("seed", "objective", "comm_aware", "duration"):
        setattr(args, k, None)
    args.no_figures = False
    return cmd_run(args)


def cmd_replay(args: argparse.Namespace) -> int:
    from missions.replay import replay_dir

    try:
        result = replay_dir(args.dir)
    except (FileNotFoundError, ValueError) as exc:
        raise UserError(str(exc)) from None
    if args.json:
        _print_json(result)
    else:
        verdict = "reproduced" if result["match"] else "DIFFERS"
        print(f"{args.dir}: {result['bearings']} bearings, {result['updates']} updates {verdict} "
              f"(max |dx| {result['max_abs_diff_x']:.2e}, max |dP| {result['max_abs_diff_P']:.2e})")
    return 0 if result["match"] else 1


# ------------------------------------------------------------------ parser


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="cotrack",
        description="Communication-aware cooperative multi-target tracking with fixed-wing UAVs "
                    "and gimbaled cameras (J. Oh, master's thesis, 2021), as a MAVLink SITL system.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)

    p = sub.add_parser("scenarios", help="list the embedded scenario presets",
                       description="List the embedded scenario presets.")
    p.set_defaults(func=cmd_scenarios)

    p = sub.add_parser("scenario", help="inspect a scenario", description="Inspect a scenario.")
    ssub = p.add_subparsers(dest="scenario_command", metavar="ACTION", required=True)
    q = ssub.add_parser("show", help="print the resolved configuration of a preset or TOML file",
                        description="Print the resolved configuration (defaults filled in, validated).")
    q.add_argument("name", help="preset name or path of a scenario .toml file")
    q.add_argument("--json", action="store_true", help="print JSON instead of TOML-like text")
    q.set_defaults(func=cmd_scenario_show)

    p = sub.add_parser("demo", help="run the embedded default mission (2 UAVs, 3 targets, lossy radio)",
                       description="Run the embedded default scenario in-process and write its summary, "
                                   "trace and figures (default out/demo/).")
    p.add_argument("--out", metavar="DIR", help="output directory (default out/demo)")
    p.add_argument("--quiet", action="store_true", help="print nothing on success")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.set_defaults(func=cmd_demo)

    p = sub.add_parser("run", help="run one in-process mission",
                       description="Run one mission in-process (all services over the in-memory bus) and "
                                   "write DIR/summary.json, DIR/trace.csv, the filter record and figures.")
    p.add_argument("scenario", help="preset name or path of a scenario .toml file")
    _add_run_options(p)
    p.add_argument("--out", metavar="DIR", help="output directory (default out/<scenario>)")
    p.add_argument("--quiet", action="store_true", help="no progress bar, print nothing on success")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    p.set_defaults(func=cmd_run)

    p = sub.add_parser("replay", help="re-run the ground station's filter from a run's record",
                       description="Re-run the ground station's filter from the bearings recorded in DIR "
                                   "and check it reproduces the recorded estimates (exit 1 if not).")
    p.add_argument("dir", help="output directory of `cotrack run`")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_replay)

    from missions import sitl  # its default speedups for the help; it registers its subcommand below

    p = sub.add_parser("bench", help="run a performance benchmark",
                       description="Run a benchmark and print its figures (always with the core count).")
    p.add_argument("topic", choices=BENCH_TOPICS, help="what to measure")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--scenario", help="scenario preset or file (where the benchmark takes one)")
    p.add_argument("--figures", metavar="DIR", help="also write figures into DIR (estimator)")
    p.add_argument("--runs", type=int, help="Monte Carlo runs (estimator, sweep)")
    p.add_argument("--duration", type=float, help="simulated seconds (mission, sitl: per speedup)")
    p.add_argument("--speedups", type=_speedup_list, metavar="S,S,...",
                   help="speedups to try, ascending (sitl; default "
                        f"{','.join(f'{v:g}' for v in sitl.BENCH_SPEEDUPS)})")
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
                        description="Copy the generated cotrack dialect (common.xml + cotrack.xml) into "
                                    "pymavlink's dialects/v20 folder (or DIR), so `--dialect cotrack` works.")
    q.add_argument("--dir", help="destination folder (default: pymavlink's installed dialects/v20)")
    q.set_defaults(func=cmd_install_dialect)

    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    func: Callable[[argparse.Namespace], int] = args.func
    try:
        return func(args)
    except (ConfigError, UserError) as exc:
        print(f"cotrack: error: {exc}", file=sys.stderr)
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
        print(f"cotrack: error: {os_error_text(exc)}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
