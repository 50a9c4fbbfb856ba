"""The `qtsd` command. Every user-facing error is one line on stderr and exit status 2."""

from __future__ import annotations

import argparse
import functools
import math
import os
import sys
from pathlib import Path

from qtsd import ONE_BLAS_THREAD
from qtsd.cli.hints import Parser, misplaced_file, refuse_unknown_arguments
from qtsd.cli.lean import defer_unused_modules
from qtsd.errors import ConfigError, QtsdError


def _positive(text: str) -> float:
    """An argparse type: a finite number above zero (a speed, a duration)."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"must be a finite number above 0, got {text}")
    return value


def _count(text: str) -> int:
    """An argparse type: a whole number of at least 1 (cycles)."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a whole number: {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, got {value}")
    return value


def _cmd_check(args) -> int:
    from qtsd.tools.check import describe
    from qtsd.config import load_config
    from qtsd.control import build_controller

    config = load_config(args.config)
    print(describe(config, build_controller(config)))
    return 0


def _cmd_sim(args) -> int:
    from qtsd.config import load_config
    from qtsd.control.model import build_linear_model
    from qtsd.scenario import load_scenario
    from qtsd.sim.dry_run import format_summary, run_scenario

    config = load_config(args.config)
    scenario = load_scenario(args.scenario, config)
    build_linear_model(config)  # refuse a bad design before anything is written
    # and a run of no cycles, or of too many to hold
    scenario.dry_run_cycles(config.controller.period_s, args.scenario or "built-in scenario")
    summary = run_scenario(scenario, config, args.controller, args.log)
    print(format_summary(summary))
    print(f"log written to {args.log}" if args.log else "no log written (add --log OUT.mcap)")
    return 0


def _cmd_compare(args) -> int:
    from qtsd.tools.compare import compare

    compare(args.scenario, args.config, args.out, args.disturbance_models, args.adaptation)
    return 0


def _cmd_bench(args) -> int:
    if args.against:
        from qtsd.tools.bench.against import run_against_bench

        run_against_bench(args.against, args.rounds, min(args.cycles, 1000))
    elif args.live:
        from qtsd.tools.bench.live import run_live_bench

        run_live_bench(args.live_cycles, args.live_s)
    elif args.loop:
        from qtsd.tools.bench.loop import run_loop_bench

        run_loop_bench(args.loop_cycles, args.service_s)
    elif args.recorder:
        from qtsd.tools.bench.recorder import run_recorder_bench

        run_recorder_bench(args.config, args.cycles)
    elif args.relinearise:
        from qtsd.tools.bench.controller import run_relinearise_bench

        run_relinearise_bench(args.config, args.cycles)
    elif args.campaign:
        from qtsd.tools.bench.campaign import run_campaign_bench

        run_campaign_bench(args.campaign_runs_per_core, args.campaign_runs)
    elif args.cli:
        from qtsd.tools.bench.cli import run_cli_bench

        run_cli_bench(args.cli_runs)
    elif args.safety:
        from qtsd.tools.bench.safety import run_safety_bench

        run_safety_bench(args.safety_cycles)
    elif args.drivers:
        from qtsd.tools.bench.controller import run_driver_bench

        run_driver_bench(args.cycles)
    else:
        from qtsd.tools.bench.controller import run_bench

        run_bench(args.config, args.cycles)
    return 0


def _cmd_campaign(args) -> int:
    from qtsd.campaign.engine import report, run_campaign
    from qtsd.campaign.spec import load_spec
    from qtsd.campaign.summary import write_summary

    spec = load_spec(args.spec)
    outcome = run_campaign(spec, args.out, args.workers, args.scheduler, args.logs, args.force)
    print(report(outcome, args.out, write_summary(spec, args.out)))
    return 0


def _cmd_rehearse(args) -> int:
    from qtsd.config import load_config
    from qtsd.identify import EXPERIMENTS, rehearse
    from qtsd.scenario import load_scenario

    config = load_config(args.config)
    scenario = load_scenario(args.scenario, config)
    if args.period_s is not None and not args.period_s > 0:
        raise QtsdError(f"--period-s must be positive, got {args.period_s}")
    r = rehearse(args.experiment, args.log, scenario, config, args.period_s)
    e = EXPERIMENTS[args.experiment]
    print(f"{e.kind}: {e.setup}")
    print(f"  identifies {e.identifies}")
    print(f"  {r.cycles} cycles every {r.plan.period_s:g} s in manual mode; true levels at the end "
          f"{', '.join(f'{h * 1e3:.1f}' for h in r.final_levels_m)} mm")
    print(f"log written to {args.log}; fit it with: qtsd identify {args.log}")
    return 0


def _cmd_identify(args) -> int:
    from qtsd.identify import identify, toml_snippet
    from qtsd.identify.report import describe

    if args.online:  # the online split estimator's trace, not the experiments' fits
        from qtsd.identify.online import online_report

        print("\n".join(online_report(args.logs)))
        return 0
    ident = identify(args.logs, args.experiment)
    for r in ident.results.values():
        print(describe(r))
    for note in ident.notes:  # what the residuals show that a fit's physics leaves out
        print(f"note: {note}")
    snippet = toml_snippet(ident)
    if args.out:
        with open(args.out, "w") as f:
            f.write(snippet)
        print(f"configuration snippet written to {args.out}")
    else:
        print()
        print(snippet, end="")
    return 0


def _cmd_plot(args) -> int:
    from qtsd.tools.plot import plot_log

    plot_log(args.log, args.output)
    print(f"wrote {args.output}")
    return 0


def _cmd_run(args) -> int:
    from qtsd.config import load_config
    from qtsd.service.journal import configure
    from qtsd.service.daemon import Options, serve

    config = load_config(args.config)
    if args.scenario:  # refused here with its path, before the daemon starts
        from qtsd.scenario import load_scenario

        load_scenario(args.scenario, config)
    options = Options(speed=args.speed, log_path=args.log, log_dir=args.log_dir, socket_path=args.socket,
                      max_cycles=args.cycles, hil_dry_run=args.hil_dry_run)
    return serve(config, options, args.scenario, configure())


def _cmd_live(args) -> int:
    from qtsd.live.app import run_live

    return run_live(args)


def _cmd_ctl(args) -> int:
    from qtsd.cli.ctl import run_ctl

    return run_ctl(args)


def _cmd_replay(args) -> int:
    from qtsd.config import load_config
    from qtsd.recording.reader import read_run
    from qtsd.tools.replay import format_report, replay, write_replay_log

    run = read_run(args.log_in)
    config = load_config(args.config) if args.config else None
    report = replay(run, config, str(args.log_in))
    print(format_report(report))
    if args.log:
        write_replay_log(args.log, run, report, config or run.config)
        print(f"replayed log written to {args.log}")
    # a determinism check that fails is a failure of the command
    return 1 if report.same_config and report.compared and not report.reproduced else 0


def _cmd_export(args) -> int:
    from qtsd.tools.export import export_csv
    from qtsd.recording.reader import read_run

    run = read_run(args.log_in)
    for path in export_csv(run, args.csv):
        print(path)
    return 0


def _cmd_repair(args) -> int:
    from qtsd.recording.compaction import repair
    from qtsd.recording.reader import log_files

    files = log_files(args.log_in)  # a file, or every file of one run's directory
    if args.output and len(files) > 1:
        raise QtsdError(f"-o {args.output}: {args.log_in} is the directory of a run; -o takes one file")
    whole = []
    for path in files:
        walked = repair(path, args.output)
        out = args.output or path
        if walked is None:
            whole.append(path)
        elif walked.headless:  # killed before its first cycle: nothing in it to keep
            done = f"{args.output} not written" if args.output else "removed"
            print(f"note: {path}: {walked.losses[0].why}; {done}")
        else:
            for loss in walked.losses:
                print(f"note: {loss.why}")
            print(f"{out}: {len(walked.messages)} messages kept, with summary and chunk index")
    if len(whole) == 1:
        print(f"{whole[0]}: closed and whole, nothing to repair")
    elif whole:
        print(f"{len(whole)} files closed and whole, nothing to repair in them")
    return 0


def _cmd_plant(args) -> int:
    from qtsd.config import load_config
    from qtsd.sim.hil import run_plant
    from qtsd.scenario import load_scenario

    config = load_config(args.config)
    scenario = load_scenario(args.scenario, config)
    run_plant(args, scenario, config)
    return 0


@functools.cache  # parsing does not change a parser; building one costs 30 ms (argparse's gettext look-ups)
def build_parser() -> argparse.ArgumentParser:
    p = Parser(prog="qtsd", description="Offset-free MPC controller for a quadruple-tank plant")
    sub = p.add_subparsers(dest="command", required=True)

    c = sub.add_parser("check", help="validate a configuration and print the model and controller it gives")
    c.add_argument("config", nargs="?", help="TOML configuration (default: the built-in paper rig)")
    c.set_defaults(func=_cmd_check)

    s = sub.add_parser("sim", help="dry run: the controller against the simulated plant, as fast as the CPU allows")
    s.add_argument("scenario", nargs="?", help="scenario TOML (default: the paper's Table II experiment)")
    s.add_argument("--log", help="write the run to this MCAP file")
    s.add_argument("--config", help="TOML configuration (default: the built-in paper rig and tuning)")
    s.add_argument("--controller", choices=["mpc", "lqr"], help="override controller.kind")
    s.set_defaults(func=_cmd_sim)

    m = sub.add_parser("compare", help="run MPC and LQR on one scenario; write a Markdown table and a figure")
    m.add_argument("scenario", nargs="?")
    m.add_argument("--out", required=True, help="output directory")
    m.add_argument("--config")
    m.add_argument("--disturbance-models", metavar="M,M,...",
                   help="run the MPC once per disturbance model (state, input, output) beside the LQR")
    m.add_argument("--adaptation", metavar="A,A,...",
                   help="run the MPC once per model.adaptation (off, advise, adopt), e.g. off,adopt")
    m.set_defaults(func=_cmd_compare)

    r = sub.add_parser("run", help="the daemon: control the plant every period until stopped (SIGTERM)")
    r.add_argument("config", nargs="?", help="TOML configuration (default: the built-in paper rig on the simulated plant)")
    r.add_argument("--scenario", help="simulated driver only: the plant truth and events to follow")
    r.add_argument("--speed", type=_positive, default=1.0, help="simulated driver only: run this many times faster than real time")
    r.add_argument("--log", help="write the run to this MCAP file")
    r.add_argument("--log-dir", help="write the run to a new MCAP file in this directory, named by its start time")
    r.add_argument("--socket", help="control socket path (default: service.socket_path, or $QTSD_SOCKET)")
    r.add_argument("--cycles", type=_count, help="stop after this many cycles")
    r.add_argument("--hil-dry-run", action="store_true",
                   help="allow --speed with a hardware driver: only against `qtsd plant --speed` on the other end")
    r.set_defaults(func=_cmd_run)

    from qtsd.cli.ctl import add_ctl_parser

    add_ctl_parser(sub, _cmd_ctl)

    lv = sub.add_parser("live", help="a live view of the running plant: a web page, Foxglove live, Prometheus")
    where = lv.add_mutually_exclusive_group()
    where.add_argument("--log-dir", help="the daemon's log directory (its run-*/ directories), followed across runs")
    where.add_argument("--log", help="the daemon's --log FILE")
    lv.add_argument("--listen", default="127.0.0.1:8765", help="Foxglove WebSocket HOST:PORT (default 127.0.0.1:8765)")
    lv.add_argument("--http", default="127.0.0.1:8080", help="the page and /metrics, HOST:PORT (default 127.0.0.1:8080)")
    lv.add_argument("--allow-remote", action="store_true", help="allow a HOST that is not loopback (with a warning)")
    lv.add_argument("--allow-control", action="store_true", help="let the page change setpoint and mode, reset trips")
    lv.add_argument("--token-file", help="with --allow-control: the token, readable by the operators' group only")
    lv.add_argument("--socket", help="the daemon's control socket (default: $QTSD_SOCKET or service.socket_path)")
    lv.add_argument("--max-clients", type=_count, default=8, help="HTTP requests in service at a time (default 8)")
    lv.add_argument("--max-streams", type=_count, default=16, help="page streams (browser tabs) at a time (default 16)")
    lv.add_argument("--allow-host", action="append", metavar="NAME",
                    help="answer this Host name too, besides loopback ones (repeatable)")
    lv.add_argument("--new-token", metavar="FILE", help="write a new control token to FILE (mode 0600), and exit")
    lv.set_defaults(func=_cmd_live)

    b = sub.add_parser("bench", help="time the controller step, the QP against OSQP, and the dry-run speed")
    b.add_argument("--config")
    b.add_argument("--cycles", type=_count, default=2000, help="controller steps to time (default 2000)")
    b.add_argument("--loop", action="store_true", help="time the daemon's loop: start-time error, drift, CPU, memory")
    b.add_argument("--loop-cycles", type=_count, default=10000, help="cycles per --loop timing run (default 10000)")
    b.add_argument("--service-s", type=_positive, default=60.0, help="seconds of the 4 s period run of --loop")
    b.add_argument("--live", action="store_true",
                   help="instead: qtsd live's latency from a committed cycle to its clients, and its CPU at 4 s")
    b.add_argument("--live-cycles", type=_count, default=150, help="cycles of the --live latency run (default 150)")
    b.add_argument("--live-s", type=_positive, default=60.0, help="seconds of the --live 4 s period run (default 60)")
    b.add_argument("--recorder", action="store_true",
                   help="instead: the recording cost per cycle, the log size per day and the replay speed")
    b.add_argument("--safety", action="store_true",
                   help="instead: the safety layer alone a cycle, replaying the weekend dry run's calls to it")
    b.add_argument("--safety-cycles", type=_count, default=3600, help="cycles of the --safety replay (default 3600)")
    b.add_argument("--drivers", action="store_true",
                   help="instead: time each hardware driver's read and write against its test double or emulator")
    b.add_argument("--relinearise", action="store_true",
                   help="instead: the cycle time of model.linearisation = \"target\" while it re-linearises, and "
                        "the IAE of a far setpoint step with each linearisation")
    b.add_argument("--campaign", action="store_true",
                   help="instead: a dry run's speed in a campaign against a bare loop, 1 and 2 workers, 1,000 runs")
    b.add_argument("--campaign-runs-per-core", type=_count, default=40, help="runs of the --campaign comparisons")
    b.add_argument("--campaign-runs", type=_count, default=1000, help="runs of the --campaign large campaign")
    b.add_argument("--cli", action="store_true",
                   help="instead: wall time and memory of qtsd --help, qtsd ctl --help and qtsd ctl status, fresh each run")
    b.add_argument("--cli-runs", type=_count, default=20, help="runs of each --cli command (default 20)")
    b.add_argument("--against", metavar="REV",
                   help="instead: controller step, dry run and recorder of this tree against git revision REV, "
                        "in alternating rounds, with ratios")
    b.add_argument("--rounds", type=_count, default=5, help="rounds per tree of --against (default 5)")
    b.set_defaults(func=_cmd_bench)

    cp = sub.add_parser("campaign", help="many dry runs over a grid and draws of parameters, on Dask")
    cp.add_argument("spec", help="campaign spec TOML (see docs/campaigns.md)")
    cp.add_argument("--out", required=True, type=Path, metavar="DIR", help="output directory (the same one resumes)")
    cp.add_argument("--workers", type=_count, help="workers of the embedded LocalCluster (default: the cores)")
    cp.add_argument("--scheduler", metavar="ADDRESS", help="an existing Dask scheduler instead (tcp://host:port)")
    cp.add_argument("--logs", action="store_true", help="write each run's MCAP log into DIR/runs/")
    cp.add_argument("--force", action="store_true", help="discard the campaign DIR holds (of another spec) and start over")
    cp.set_defaults(func=_cmd_campaign)

    from qtsd.identify.experiments import EXPERIMENTS

    rh = sub.add_parser("rehearse", help="dry run of an identification experiment (Section II.B) in manual mode")
    rh.add_argument("experiment", choices=list(EXPERIMENTS), help="which experiment")
    rh.add_argument("--log", required=True, help="write the run to this MCAP file")
    rh.add_argument("--scenario", help="scenario TOML whose [plant] is the simulated truth (default: Table II's)")
    rh.add_argument("--config", help="TOML configuration (default: the built-in paper rig)")
    rh.add_argument("--period-s", type=_positive, help="sampling period (default: the experiment's, else the config's)")
    rh.set_defaults(func=_cmd_rehearse)

    i = sub.add_parser("identify", help="fit a1..a4, gamma_a, gamma_b and the pump calibration from experiment logs")
    i.add_argument("logs", nargs="+", metavar="LOG", help="MCAP logs of the experiments")
    i.add_argument("--experiment", choices=list(EXPERIMENTS), action="append",
                   help="the experiment of logs that do not record it: once for all logs, or once per LOG in order")
    i.add_argument("--out", help="write the configuration snippet (TOML) here instead of printing it")
    i.add_argument("--online", action="store_true", help="run the online estimate of gamma_a, gamma_b over each LOG (any run) and print its trace")
    i.set_defaults(func=_cmd_identify)

    pt = sub.add_parser("plot", help="draw a log like the paper's figures: levels, pumps, disturbances, faults")
    pt.add_argument("log", help="MCAP log")
    pt.add_argument("-o", "--output", required=True, help="PNG file to write")
    pt.set_defaults(func=_cmd_plot)

    r = sub.add_parser("replay", help="run the controller again on a log's measurements; compare the commands")
    r.add_argument("log_in", metavar="LOG", help="an MCAP log, or the directory of one run's rotated files")
    r.add_argument("--config", help="replay with this configuration instead of the recorded one")
    r.add_argument("--log", help="write the replayed cycles to this MCAP file")
    r.set_defaults(func=_cmd_replay)

    e = sub.add_parser("export", help="write a log as one CSV per topic, plus its metadata")
    e.add_argument("log_in", metavar="LOG", help="an MCAP log, or the directory of one run's rotated files")
    e.add_argument("--csv", required=True, metavar="DIR", help="output directory")
    e.set_defaults(func=_cmd_export)

    rp = sub.add_parser("repair", help="finish a log whose writer was killed: summary and index, so viewers open it")
    rp.add_argument("log_in", metavar="LOG", help="an MCAP log file, or the directory of one run's rotated files")
    rp.add_argument("-o", "--output", help="write the repaired log here (default: replace LOG, via a temporary file)")
    rp.set_defaults(func=_cmd_repair)

    pl = sub.add_parser("plant", help="the simulated plant in real time behind emulated ADAM modules on a serial line")
    pl.add_argument("scenario", nargs="?", help="scenario TOML: the plant's truth and events (default: Table II)")
    line = pl.add_mutually_exclusive_group(required=True)
    line.add_argument("--port", help="serial port to serve on (e.g. a USB-RS485 adapter)")
    line.add_argument("--pty", action="store_true", help="make a pseudo-terminal and print its path")
    pl.add_argument("--link", help="also symlink the port at this stable path (replaced on each start)")
    pl.add_argument("--baudrate", type=_count, default=9600, help="for --port (default 9600)")
    pl.add_argument("--config", help="configuration: calibration, and the [driver] adam addresses and checksum")
    pl.add_argument("--log", help="write the plant's true state to this MCAP file (/qtsd/sim/plant)")
    pl.add_argument("--duration-s", type=_positive, help="stop after this long (default: the scenario's duration)")
    pl.add_argument("--speed", type=_positive, default=1.0,
                    help="run the plant this many times faster than real time (with `qtsd run --speed` the same)")
    em = pl.add_argument_group("the emulated modules (drivers/adam_emulator.py)")
    em.add_argument("--watchdog-dialect", choices=("X0X1", "XY"), default="X0X1",
                    help="the ADAM-4024's watchdog commands: $AAX0nnnn/$AAX1 (default) or $AAXnnnn/$AAY")
    em.add_argument("--input-range", default="07", metavar="CODE",
                    help="the ADAM-4017+ range code of every channel (default 07, 4-20 mA; 08 is +-10 V)")
    em.add_argument("--late-replies-s", type=_positive, metavar="S",
                    help="once the faults begin, every reply comes this many (wall) seconds late")
    em.add_argument("--late-module", choices=("both", "4017", "4024"), default="both",
                    help="whose replies --late-replies-s delays (default both)")
    em.add_argument("--over-range", choices=("value", "marker"),
                    help="once the faults begin, every input reads over range: +99.999 (value) or +999999 (marker)")
    em.add_argument("--faults-from-s", type=float, metavar="T",
                    help="plant time at which --late-replies-s and --over-range begin (default: on SIGUSR1)")
    pl.set_defaults(func=_cmd_plant)
    return p


def _one_line(message: str) -> str:
    """An error message as the single line the CLI promises (a message of several lines is joined)."""
    return "; ".join(part.strip() for part in message.splitlines() if part.strip())


# Per command: the option that writes, and the arguments it reads (an output must not be one of them).
_OUTPUTS = {"replay": ("log", "--log", ("log_in", "config")), "export": ("csv", "--csv", ("log_in",)),
            "plot": ("output", "-o", ("log",)), "compare": ("out", "--out", ("scenario", "config")),
            "sim": ("log", "--log", ("scenario", "config")), "plant": ("log", "--log", ("scenario", "config")),
            "identify": ("out", "--out", ("logs",)), "rehearse": ("log", "--log", ("scenario", "config")),
            "run": ("log", "--log", ("config", "scenario")), "campaign": ("out", "--out", ("spec",))}


def _refuse_overwriting_inputs(args) -> None:
    if args.command not in _OUTPUTS:
        return  # `qtsd repair LOG` rewrites LOG on purpose, through a temporary file
    from qtsd.recording.logfile import refuse_output_on_input

    dest, option, sources = _OUTPUTS[args.command]
    inputs = []
    for name in sources:
        value = getattr(args, name, None)
        inputs += value if isinstance(value, list) else [value]
    refuse_output_on_input(getattr(args, dest, None), inputs, option)


def main(argv: list[str] | None = None) -> int:
    _one_blas_thread_unless_set()
    try:
        try:
            return _main(argv)
        finally:  # also after --help: a reader that has gone (`| head`) is found here, not at the exit
            sys.stdout.flush()
    except BrokenPipeError:
        return _quiet_on_broken_pipe()


def _one_blas_thread_unless_set() -> None:
    """One BLAS thread for every command (qtsd.ONE_BLAS_THREAD says why), unless the user chose otherwise.

    Only an environment variable set before numpy is first imported takes effect, and no command has
    imported it yet here (tests/cli/test_imports.py). A variable the user set, even to another count, is
    left as it is."""
    for name, value in ONE_BLAS_THREAD.items():
        os.environ.setdefault(name, value)


def _main(argv: list[str] | None) -> int:
    parser = build_parser()
    args, extras = parser.parse_known_args(argv)
    if extras:
        refuse_unknown_arguments(parser, args, extras)
    if args.command != "ctl":  # the operator's client reads no log, and loads nothing it does not run
        defer_unused_modules()  # before numpy and scipy: what scipy loads and no command uses waits (qtsd.cli.lean)
        from qtsd.recording import reader as logs

        logs.loss_reporter = print  # every tool that reads a log says what it lost and why
    try:
        _refuse_overwriting_inputs(args)
        return args.func(args)
    except ConfigError as e:
        print(f"qtsd {args.command}: {misplaced_file(args) or _one_line(str(e))}", file=sys.stderr)
        return 2
    except QtsdError as e:
        print(f"qtsd {args.command}: {_one_line(str(e))}", file=sys.stderr)
        return 2
    except OSError as e:  # an output file or directory that cannot be written
        if isinstance(e, BrokenPipeError) and _stdout_gone():
            raise  # the reader of our output left: not an error (main)
        print(f"qtsd {args.command}: {f'{e.filename}: ' if e.filename else ''}{e.strerror or e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"qtsd {args.command}: interrupted", file=sys.stderr)
        return 130


# `qtsd check | head -1`: the reader left, which is not an error. As a program killed by SIGPIPE (the
# status a shell reports under `set -o pipefail`, 128 + 13); Python ignores SIGPIPE and raises instead.
BROKEN_PIPE_STATUS = 141


def _stdout_gone() -> bool:
    """Whether stdout is a pipe that nobody reads any more (Linux's poll says POLLERR for its writer), so that
    a broken pipe elsewhere (a socket, a child's pipe) stays an error that is said."""
    import select

    try:
        fd = sys.stdout.fileno()
    except (AttributeError, ValueError, OSError):  # not a file (a test's capture)
        return False
    poller = select.poll()
    poller.register(fd, select.POLLOUT)
    return any(events & select.POLLERR for _, events in poller.poll(0))


def _quiet_on_broken_pipe() -> int:
    """Nothing more to say: stdout goes to /dev/null so that the exit's own flush cannot complain either.

    The recipe of Python's documentation (library/signal.html, "Note on SIGPIPE").
    """
    import os

    try:
        fd = sys.stdout.fileno()
    except (AttributeError, ValueError, OSError):
        return BROKEN_PIPE_STATUS
    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, fd)
    return BROKEN_PIPE_STATUS


if __name__ == "__main__":
    sys.exit(main())
