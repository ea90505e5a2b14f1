"""The ``scdmpc`` command line: one console script with subcommands.

Exit statuses: 0 the run reached the formation without collision; 1 it ran but did not (the
summary is still written); 2 bad input (unreadable or inconsistent scenario, unknown option,
impossible parameters) with a one-line error on stderr and nothing written.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path
from typing import Any

from common.config import Config, describe, load_config
from common.errors import ConfigError, ScdmpcError
from common.families import GENERATORS, family_scenario
from common.files import write_json_atomic
from common.runspec import claim_run_dir
from common.scenario import Scenario, formation, load_scenario
from deploy.args import (
    EXIT_BAD_INPUT,
    EXIT_NOT_REACHED,
    EXIT_OK,
    OneLineParser,
    positive_int,
    seconds,
    seed_number,
    sigterm_as_interrupt,
)
from deploy.progress import Progress
from deploy.solvers import add_parser as add_build_solvers_parser
from deploy.solvers import prepare_solvers


def add_run_options(p: argparse.ArgumentParser) -> None:
    """The options shared by ``sim`` and the fleet launcher."""
    p.add_argument("--controller", choices=("scdmpc", "cmpc"), default="scdmpc",
                   help="distributed SCDMPC or the centralized CMPC baseline (default: scdmpc)")
    p.add_argument("--vehicles", type=positive_int, default=None,
                   help="number of vehicles of the random formation (default 4; with --scenario: must match the file)")
    p.add_argument("--seed", type=seed_number, default=1, help="seed of the random start poses (default 1)")
    p.add_argument("--scenario", type=Path, default=None, help="scenario TOML file instead of the random formation")
    p.add_argument("--scenario-family", default=None, choices=tuple(GENERATORS), metavar="FAMILY",
                   help=f"a seeded scenario family instead of the formation: {', '.join(GENERATORS)} "
                        "(docs/scenarios.md)")
    p.add_argument("--duration", type=seconds, default=None, help="simulated seconds (default: sim.duration_s = 40)")
    p.add_argument("--config", type=Path, default=None, help="config TOML file (see `scdmpc config`)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="SECTION.FIELD=VALUE",
                   help="override one config setting, repeatable, e.g. --set controller.horizon_steps=12")
    p.add_argument("--wifi-delay", type=float, default=None, metavar="MS", help="mean one-way WiFi delay [ms]")
    p.add_argument("--wifi-jitter", type=float, default=None, metavar="MS", help="WiFi delay standard deviation [ms]")
    p.add_argument("--eth-delay", type=float, default=None, metavar="MS", help="mean one-way Ethernet delay [ms]")
    p.add_argument("--eth-jitter", type=float, default=None, metavar="MS", help="Ethernet delay standard deviation [ms]")
    p.add_argument("--loss", type=float, default=None, metavar="P", help="loss probability of every WiFi and Ethernet link")
    p.add_argument("--out", type=Path, required=True, help="output directory (created; summary.json goes here)")
    p.add_argument("--overwrite", action="store_true",
                   help="replace the run an existing --out holds (default: refuse such a folder)")
    p.add_argument("--quiet", action="store_true", help="no progress output")


def network_overrides(args: argparse.Namespace) -> list[str]:
    """The config overrides of the network options (in-process: they make sim.timing = auto modelled)."""
    out = []
    for flag, key in (("wifi_delay", "network.wifi.delay_ms"), ("wifi_jitter", "network.wifi.jitter_ms"),
                      ("eth_delay", "network.eth.delay_ms"), ("eth_jitter", "network.eth.jitter_ms")):
        value = getattr(args, flag, None)
        if value is not None:
            out.append(f"{key}={value}")
    if getattr(args, "loss", None) is not None:
        out += [f"network.wifi.loss={args.loss}", f"network.eth.loss={args.loss}"]
    return out


def prepare_run(args: argparse.Namespace) -> tuple[Config, Scenario]:
    """Validate everything a run needs before anything is written; raise ConfigError."""
    overrides = [*network_overrides(args), *args.overrides]
    if args.duration is not None:
        overrides.append(f"sim.duration_s={args.duration}")
    cfg = load_config(args.config, overrides)
    scenario = build_scenario(args, cfg)
    if args.out.exists() and not args.out.is_dir():
        raise ConfigError(f"--out {args.out} exists and is not a directory")
    check_writable(args.out)
    claim_run_dir(args.out, args.overwrite)
    return cfg, scenario


def check_writable(out: Path) -> None:
    """Fail before any work if ``out`` cannot be created or written; leaves nothing behind."""
    base = out.resolve()
    while not base.exists():
        base = base.parent
    try:
        tempfile.TemporaryDirectory(dir=base).cleanup()
    except OSError as exc:
        raise ConfigError(f"--out {out}: cannot write there ({exc.strerror or exc})") from None


def build_scenario(args: argparse.Namespace, cfg: Config) -> Scenario:
    """The run's scenario: a family, a file or the formation (``--vehicles``, ``--seed``); raise ConfigError."""
    if args.scenario is not None and getattr(args, "scenario_family", None) is not None:
        raise ConfigError("--scenario and --scenario-family: give one of them")
    if getattr(args, "scenario_family", None) is not None:
        scenario = family_scenario(args.scenario_family, args.vehicles or 4, args.seed, cfg)
    elif args.scenario is not None:
        scenario = load_scenario(args.scenario, cfg)
        if args.vehicles is not None and args.vehicles != scenario.n:
            raise ConfigError(f"--vehicles {args.vehicles} contradicts the scenario file {args.scenario}, "
                              f"which has {scenario.n} vehicles")
        scenario = Scenario(scenario.area_m, scenario.starts, scenario.goals, scenario.approach_m, args.seed,
                            scenario.source)
    else:
        scenario = formation(args.vehicles or 4, args.seed, cfg)
    return scenario


RESULT_KEYS = ("reached_formation", "time_to_formation_s", "vehicles_at_goal", "goal_distance_left", "collisions",
               "min_distance_m", "path_deviation_m", "speed_deviation_mps", "max_computation_time_ms",
               "p50_computation_time_ms", "max_inconsistency_m", "sync_rounds_max", "outer_iterations_max", "fallbacks")


def print_result(summary: dict) -> None:
    width = max(len(k) for k in RESULT_KEYS)
    print(f"{summary['controller']} with {summary['vehicles']} vehicles, seed {summary['seed']}, "
          f"{summary['steps']} steps ({summary['sim_time_s']} s simulated)")
    for k in RESULT_KEYS:
        v = summary.get(k)
        text = f"{v:.4g}" if isinstance(v, float) else str(v)
        print(f"  {k:<{width}}  {text}")


def cmd_sim(args: argparse.Namespace) -> int:
    from deploy.inprocess import simulate

    cfg, scenario = prepare_run(args)
    prepare_solvers(cfg, args.controller, scenario.n, args.quiet)
    progress = Progress(f"{args.controller} x{scenario.n}", not args.quiet)
    outcome = simulate(scenario, cfg, args.controller, progress, bank=args.solvers)
    progress.close()
    args.out.mkdir(parents=True, exist_ok=True)
    summary = dict(outcome.summary)
    write_json_atomic(args.out / "summary.json", summary)
    write_json_atomic(args.out / "run.json", {"config": cfg.to_dict(), "scenario": scenario.to_dict(),
                                              "steps": outcome.metrics.per_step})
    if not args.quiet:
        print_result(summary)
    return EXIT_OK if summary["reached_formation"] and summary["collisions"] == 0 else EXIT_NOT_REACHED


def cmd_launch(args: argparse.Namespace) -> int:
    from deploy.fleet.hosts import load_inventory
    from deploy.fleet.launch import launch_overrides, run_fleet

    args.overrides = [*launch_overrides(args), *args.overrides]
    cfg, scenario = prepare_run(args)
    inventory = load_inventory(args.hosts, args.controller, scenario.n) if args.hosts is not None else None
    prepare_solvers(cfg, args.controller, scenario.n, args.quiet)
    summary = run_fleet(cfg, scenario, args.controller, args.out, args.timeout, args.quiet, args.kills,
                        foxglove_port=args.foxglove, overwrite=args.overwrite, inventory=inventory)
    if not args.quiet:
        print_result(summary)
        net = summary["network"]
        print(f"  processes                {len(summary['processes'])} "
              f"({', '.join(sorted({p['role'] for p in summary['processes']}))}), failures: {len(summary['process_failures'])}")
        print(f"  timing                   {summary.get('timing')}")
        print(f"  messages relayed         {net['messages_relayed']}, dropped {sum(net['messages_dropped'].values())}")
        for kind in ("eth", "wifi"):
            d = net[f"{kind}_delay_ms"]
            if d["count"]:
                print(f"  {kind} delay p50 / p99     {d['p50']:.2f} / {d['p99']:.2f} ms ({d['count']} messages)")
        print(f"  log                      {args.out / 'run.mcap'}")
    return EXIT_OK if summary["reached_formation"] and summary["collisions"] == 0 else EXIT_NOT_REACHED


def cmd_netem(args: argparse.Namespace) -> int:
    from deploy.fleet.netem import cmd_netem as run

    return run(args)


def cmd_info(args: argparse.Namespace) -> int:
    from deploy.logs.info import cmd_info as run

    return run(args)


def cmd_scenario(args: argparse.Namespace) -> int:
    """Draw a scenario (starts, goals, reference paths) to a PNG file; print its poses as scenario TOML."""
    from deploy.plotting import draw_scenario, pyplot, save

    cfg = load_config(args.config, args.overrides)
    scenario = build_scenario(args, cfg)
    if args.out.suffix.lower() != ".png":
        raise ConfigError(f"--out {args.out}: expected a .png file")
    if not args.out.parent.is_dir():
        raise ConfigError(f"--out {args.out}: the folder {args.out.parent} does not exist")
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(6, 6 * scenario.area_m[1] / scenario.area_m[0]))
    draw_scenario(ax, scenario, scenario.paths(cfg), cfg.vehicle.length_m, cfg.vehicle.width_m)
    ax.set_title(f"{scenario.source}, {scenario.n} vehicles, seed {scenario.seed}", fontsize=9)
    save(fig, args.out)
    print(f"area = [{scenario.area_m[0]}, {scenario.area_m[1]}]")
    for s0, g in zip(scenario.starts, scenario.goals):
        print(f"[[vehicles]]\nstart = [{s0[0]:.4f}, {s0[1]:.4f}, {s0[2]:.5f}]\ngoal = [{g[0]:.4f}, {g[1]:.4f}, {g[2]:.5f}]")
    return EXIT_OK


def cmd_config(args: argparse.Namespace) -> int:
    if args.check is not None:
        load_config(args.check)
        print(f"{args.check}: valid")
        return EXIT_OK
    sys.stdout.write(describe())
    return EXIT_OK


def cmd_bench(args: argparse.Namespace) -> int:
    from deploy.study import bench

    return bench.main(args)


def _add_scenario_parser(p: argparse.ArgumentParser) -> None:
    p.add_argument("--vehicles", type=positive_int, default=None, help="number of vehicles (default 4)")
    p.add_argument("--seed", type=seed_number, default=1, help="seed (default 1)")
    p.add_argument("--scenario", type=Path, default=None, help="scenario TOML file")
    p.add_argument("--scenario-family", default=None, choices=tuple(GENERATORS), metavar="FAMILY",
                   help=f"one of {', '.join(GENERATORS)} (default: the formation)")
    p.add_argument("--config", type=Path, default=None, help="config TOML file")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="SECTION.FIELD=VALUE")
    p.add_argument("--out", type=Path, required=True, help="the PNG file to write")
    p.set_defaults(func=cmd_scenario)


def _add_log_parsers(sub: argparse._SubParsersAction) -> None:
    """The commands that read a run's log: info, repair, export, report, rerun, replay."""
    p = sub.add_parser("info", help="what a run's MCAP log holds: duration, channels, links, config, scenario")
    p.add_argument("log", type=Path, help="a run.mcap file")
    p.set_defaults(func=cmd_info)
    from deploy.logs import repair

    repair.add_arguments(sub.add_parser("repair", help="make a truncated (lab killed) or unindexed log a complete indexed "
                                                       "one that seeking readers and Foxglove open"))
    from deploy.foxglove import export

    export.add_export_parser(sub)
    p = sub.add_parser("report", help="recompute a run's summary from its MCAP log; figures and an HTML page")
    from deploy.logs import report

    report.add_arguments(p)
    p.set_defaults(func=report.cmd_report)
    p = sub.add_parser("rerun", help="re-execute one agent offline on its recorded inputs and compare with the log")
    from deploy.logs import rerun

    rerun.add_arguments(p)
    p.set_defaults(func=rerun.cmd_rerun)
    p = sub.add_parser("replay", help="republish a run's MCAP log on Zenoh at the recorded timing (rate, filters, pause)")
    from deploy.logs import replay

    replay.add_arguments(p)
    p.set_defaults(func=replay.cmd_replay)


def build_parser() -> argparse.ArgumentParser:
    parser = OneLineParser(prog="scdmpc", description="SCDMPC fleet: distributed MPC of CPM Lab vehicles.")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=OneLineParser)
    p = sub.add_parser("sim", help="in-process closed-loop simulation of the formation scenario")
    add_run_options(p)
    p.set_defaults(func=cmd_sim)
    p = sub.add_parser("launch", help="run the networked fleet: lab simulator + one process per agent over Zenoh")
    add_run_options(p)
    from deploy.fleet.launch import add_launch_options

    add_launch_options(p)
    p.set_defaults(func=cmd_launch)
    p = sub.add_parser("netem", help="change the emulated links of a running fleet (recorded in its MCAP log)")
    p.add_argument("--run", type=Path, required=True, help="the running fleet's output directory")
    p.add_argument("target", help="wifi | eth (every link of the kind) | wifi:<i> | eth:<q>-><j> | show")
    p.add_argument("--delay", dest="delay_ms", type=float, default=None, metavar="MS", help="mean one-way delay [ms]")
    p.add_argument("--jitter", dest="jitter_ms", type=float, default=None, metavar="MS", help="delay std. dev. [ms]")
    p.add_argument("--loss", dest="loss", type=float, default=None, metavar="P", help="loss probability")
    p.set_defaults(func=cmd_netem)
    p = sub.add_parser("experiment", help="a grid of runs (controllers x vehicles x seeds x delays): results.csv, table.md, figures")
    from deploy.study import experiment

    experiment.add_arguments(p)
    p.set_defaults(func=experiment.cmd_experiment)
    _add_log_parsers(sub)
    _add_scenario_parser(sub.add_parser("scenario", help="draw a scenario (family, file or formation) to a PNG; "
                                                         "print it as scenario TOML"))
    add_build_solvers_parser(sub)
    p = sub.add_parser("config", help="print every config setting with default, unit and meaning")
    p.add_argument("--check", type=Path, default=None, help="validate a config file instead")
    p.set_defaults(func=cmd_config)
    p = sub.add_parser("bench", help="benchmarks (solver scaling, controller scaling)")
    from deploy.study import bench

    bench.add_arguments(p)
    p.set_defaults(func=cmd_bench)
    return parser


def main(argv: list[str] | None = None, solvers: Any = None) -> int:
    """``scdmpc ARGV``; its exit status. solvers: an SCDMPC solver bank built already, for ``sim`` (a run forked from
    the experiment's run host, :mod:`deploy.study.runhost`); None: the run builds its own."""
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # usage errors (status 2) and --help (status 0)
        return int(exc.code or 0)
    args.solvers = solvers
    try:
        with sigterm_as_interrupt():  # terminated: stop the processes started and write what is there, as on Ctrl-C
            return int(args.func(args))
    except ConfigError as exc:
        print(f"scdmpc {args.command}: error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except ScdmpcError as exc:
        print(f"scdmpc {args.command}: failed: {exc}", file=sys.stderr)
        return EXIT_NOT_REACHED
    except KeyboardInterrupt:
        print(f"scdmpc {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
