"""The `qtsd` command. Every user-facing error is one line on stderr and exit status 2."""

from __future__ import annotations

import argparse
import sys

from .errors import QtsdError


def _cmd_check(args) -> int:
    from .check import describe
    from .config import load_config
    from .control import build_controller

    config = load_config(args.config)
    print(describe(config, build_controller(config)))
    return 0


def _cmd_sim(args) -> int:
    from .config import load_config
    from .control.model import build_linear_model
    from .scenario import load_scenario
    from .simulate import format_summary, run_scenario

    config = load_config(args.config)
    scenario = load_scenario(args.scenario)
    build_linear_model(config)  # refuse a bad design before anything is written
    summary = run_scenario(scenario, config, args.controller, args.log)
    print(format_summary(summary))
    print(f"log written to {args.log}" if args.log else "no log written (add --log OUT.mcap)")
    return 0


def _cmd_compare(args) -> int:
    from .compare import compare

    compare(args.scenario, args.config, args.out)
    return 0


def _cmd_bench(args) -> int:
    from .bench import run_bench

    if args.drivers:
        from .bench import run_driver_bench

        run_driver_bench(args.cycles)
        return 0
    run_bench(args.config, args.cycles)
    return 0


def _cmd_plant(args) -> int:
    from .config import load_config
    from .plant import run_plant
    from .scenario import load_scenario

    config = load_config(args.config)
    scenario = load_scenario(args.scenario)
    run_plant(args, scenario, config)
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="qtsd", description="Offset-free MPC controller for a quadruple-tank plant")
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
    m.set_defaults(func=_cmd_compare)

    b = sub.add_parser("bench", help="time the controller step, the QP against OSQP, and the dry-run speed")
    b.add_argument("--config")
    b.add_argument("--cycles", type=int, default=2000, help="controller steps to time (default 2000)")
    b.add_argument("--drivers", action="store_true",
                   help="instead: time each hardware driver's read and write against its test double or emulator")
    b.set_defaults(func=_cmd_bench)

    pl = sub.add_parser("plant", help="the simulated plant in real time behind emulated ADAM modules on a serial line")
    pl.add_argument("scenario", nargs="?", help="scenario TOML: the plant's truth and events (default: Table II)")
    line = pl.add_mutually_exclusive_group(required=True)
    line.add_argument("--port", help="serial port to serve on (e.g. a USB-RS485 adapter)")
    line.add_argument("--pty", action="store_true", help="make a pseudo-terminal and print its path")
    pl.add_argument("--link", help="also symlink the port at this stable path (replaced on each start)")
    pl.add_argument("--baudrate", type=int, default=9600, help="for --port (default 9600)")
    pl.add_argument("--config", help="configuration: calibration, and the [driver] adam addresses and checksum")
    pl.add_argument("--log", help="write the plant's true state to this MCAP file (/qtsd/sim/plant)")
    pl.add_argument("--duration-s", type=float, help="stop after this long (default: the scenario's duration)")
    pl.set_defaults(func=_cmd_plant)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except QtsdError as e:
        print(f"qtsd {args.command}: {e}", file=sys.stderr)
        return 2
    except OSError as e:  # an output file or directory that cannot be written
        print(f"qtsd {args.command}: {e.filename or ''}: {e.strerror or e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"qtsd {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
