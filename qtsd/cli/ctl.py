"""`qtsd ctl`: the operator's client for the daemon's control socket."""

from __future__ import annotations

import json
import os

# Only what the client runs: not qtsd.config (pydantic, and scipy through the plant's physics) nor numpy.
from qtsd import DEFAULT_SOCKET_PATH
from qtsd.errors import QtsdError
from qtsd.mode import OPERATOR_MODES
from qtsd.service.control_socket import request

# as qtsd.runtime.commands.MODEL_ACTIONS (the client does not import the runtime: numpy, pydantic)
MODEL_ACTIONS = ("status", "freeze", "resume", "adopt", "revert")
DEFAULT_SOCKET = DEFAULT_SOCKET_PATH  # the daemon's default (ServiceSection takes it from there too)


def add_ctl_parser(sub, func) -> None:
    c = sub.add_parser("ctl", help="talk to a running daemon: status, setpoint, mode, reset, ack, experiment, model")
    c.add_argument("--socket", help=f"control socket (default: $QTSD_SOCKET or {DEFAULT_SOCKET})")
    c.add_argument("--json", action="store_true", help="print the daemon's reply as JSON")
    ops = c.add_subparsers(dest="op", required=True)
    ops.add_parser("status", help="levels, setpoints, mode, alarms, trips, last cycle timing")
    sp = ops.add_parser("setpoint", help="new setpoint for h2 and h4 (checked against the feasible steady states)")
    sp.add_argument("h2_m", type=float)
    sp.add_argument("h4_m", type=float)
    m = ops.add_parser("mode", help="auto | manual [--flows A B] | safe")
    m.add_argument("mode", choices=[str(m) for m in OPERATOR_MODES])
    m.add_argument("--flows", nargs=2, type=float, metavar=("A_M3S", "B_M3S"),
                   help="manual pump flows in m^3/s (0 = off); default: hold the present flows")
    r = ops.add_parser("reset", help="reset a latched high-high trip (all, or one tank)")
    r.add_argument("tank", nargs="?", choices=["T1", "T2", "T3", "T4"])
    a = ops.add_parser("ack", help="acknowledge an alarm (as status lists it), or all of them")
    a.add_argument("alarm", nargs="?", default="all", metavar="ALARM|all",
                   help="e.g. sensor_failed:h2 (default: all)")
    e = ops.add_parser("experiment", help="identification experiment: pumps in manual through flow steps")
    e.add_argument("name", help="what the experiment is, e.g. drain-T2-T4 or gamma-steps (recorded in the log)")
    e.add_argument("--step", action="append", nargs=3, type=float, required=True, metavar=("A_M3S", "B_M3S", "HOLD_S"),
                   help="one step: pump flows and how long to hold them; repeat for more steps")
    md = ops.add_parser("model", help="model.adaptation: status | freeze | resume | adopt | revert")
    md.add_argument("action", choices=MODEL_ACTIONS,
                    help="status: the split in use, the estimate, its advice; freeze/resume: automatic adoption "
                         "stops/starts again; adopt: the confident estimate now; revert: the configured split and "
                         "outlets (frozen with model.adaptation = adopt)")
    c.set_defaults(func=func)


def build_request(args) -> dict:
    if args.op == "status":
        return {"cmd": "status"}
    if args.op == "setpoint":
        return {"cmd": "setpoint", "h2_m": args.h2_m, "h4_m": args.h4_m}
    if args.op == "mode":
        req = {"cmd": "mode", "mode": args.mode}
        if args.flows is not None:
            req["flows_m3s"] = list(args.flows)
        return req
    if args.op == "reset":
        return {"cmd": "reset", **({"tank": args.tank} if args.tank else {})}
    if args.op == "ack":
        return {"cmd": "ack", **({"alarm": args.alarm} if args.alarm != "all" else {})}
    if args.op == "model":
        return {"cmd": "model", "action": args.action}
    return {"cmd": "experiment", "name": args.name,
            "steps": [{"flows_m3s": [a, b], "hold_s": h} for a, b, h in args.step]}


def _mm(v) -> str:
    return "--" if v is None else f"{v * 1e3:6.1f}"


def format_status(s: dict) -> str:
    lines = [f"qtsd {s['version']}: mode {s['mode']} (outputs {s.get('output_mode')}), cycle {s['cycle']}, "
             f"t = {s['t_s']:.1f} s"]
    lv, est = s.get("levels_m") or [None] * 4, s.get("estimate_m") or [None] * 4
    lines.append("  level [mm]     " + " ".join(f"T{i + 1} {_mm(h)}" for i, h in enumerate(lv)))
    lines.append("  estimate [mm]  " + " ".join(f"T{i + 1} {_mm(h)}" for i, h in enumerate(est)))
    lines.append(f"  setpoint [mm]  h2 {_mm(s['setpoint_m'][0])}  h4 {_mm(s['setpoint_m'][1])}")
    q = s.get("pump_flow_m3s") or [None, None]
    why = s.get("pumps") or {}
    limits = [p.get("limit") for p in why.get("pumps", [])] or [None, None]
    lines.append("  pumps [ml/s]   " + "  ".join(f"{p} {'--' if v is None else f'{v * 1e6:.2f}'}"
                                                 + (f" (at {lim} flow limit)" if lim else "")
                                                 for p, v, lim in zip("AB", q, limits)))
    if why.get("summary"):
        lines.append(f"  why            {why['summary']}")
    t = s["last_cycle"]
    lines.append(f"  last cycle     start error {t['start_error_s'] * 1e3:.2f} ms, took {t['cycle_s'] * 1e3:.2f} ms"
                 + (", OVERRUN" if t.get("overrun") else ""))
    if s.get("deadlines_skipped"):
        lines.append(f"  deadlines      {s['deadlines_skipped']} skipped since start (cycles that overran)")
    if s.get("journal_dropped_lines"):
        lines.append(f"  journal        {s['journal_dropped_lines']} line(s) dropped: stderr is broken or stalled; "
                     "the MCAP log has every event")
    lines.append(f"  trips          {', '.join(s['trips']) or 'none'}")
    lines += _alarm_lines(s)
    if s.get("fault"):
        lines.append(f"  fault          {s['fault']}")
    if s.get("experiment"):
        lines.append(f"  experiment     {s['experiment']} running")
    return "\n".join(lines)


def _split(pair) -> str:
    return "--" if not pair else f"gamma_a {pair[0]:.3f}, gamma_b {pair[1]:.3f}"


def _outlets(pair) -> str:
    """The outlets a2, a4 (m^2) in mm^2, as the operator reads them off the rig's drawings."""
    return f"a2 {pair[0] * 1e6:.3f}, a4 {pair[1] * 1e6:.3f} mm^2"


def format_model(s: dict) -> str:
    """A model reply: what the command did (if anything), then the adaptation as it stands."""
    lines = [f"ok: {s['done']}"] if s.get("done") else []
    adopting = "frozen by the operator (qtsd ctl model resume)" if s["frozen"] else (
        "adopting" if s["adaptation"] == "adopt" else "advising only")
    lines.append(f"model.adaptation {s['adaptation']}: {adopting}")
    lines.append(f"  model in use   {_split(s['model_gamma'])} (configured: {_split(s['configured_gamma'])})")
    if s.get("model_outlets_m2"):  # a daemon from before the outlets were adopted has none
        lines.append(f"  outlets in use {_outlets(s['model_outlets_m2'])} (configured: "
                     f"{_outlets(s['configured_outlets_m2'])})")
    est, hw = s.get("estimate"), s.get("half_width")
    lines.append("  estimate       " + ("no informative window yet" if not est else
                                      f"gamma_a {est[0]:.3f} +- {hw[0]:.3f}, gamma_b {est[1]:.3f} +- {hw[1]:.3f} (95 %)"))
    oe, ow = s.get("outlet_estimate_m2"), s.get("outlet_half_width_m2") or [float("nan")] * 2
    if oe:
        lines.append(f"  outlets est.   a2 {oe[0] * 1e6:.3f} +- {ow[0] * 1e6:.3f}, a4 {oe[1] * 1e6:.3f} +- "
                     f"{ow[1] * 1e6:.3f} mm^2 (95 %)")
    lines.append(f"  advice         {s['advice']}: {s['advice_sentence']}")
    if s["adaptation"] == "adopt" and not s["frozen"] and s.get("period_left_s"):
        lines.append(f"  next adoption  not before {s['period_left_s']:.0f} s from now (model.adaptation_period_s)")
    return "\n".join(lines)


STATE_WORDS = {"active_unacknowledged": "ACTIVE, UNACKNOWLEDGED", "cleared_unacknowledged": "CLEARED, UNACKNOWLEDGED",
               "active_acknowledged": "active, acknowledged"}


def _alarm_lines(s: dict) -> list[str]:
    """The alarms as the register lists them (qtsd.safety.alarms): what waits for the operator first,
    including those whose cause has cleared; a daemon without the list gives its active alarms."""
    rows = s.get("alarm_list")
    if rows is None:
        return ["  alarms         " + ("none" if not s["alarms"] else "")] + \
            [f"    {k}: {v}" for k, v in sorted(s["alarms"].items())]
    waiting = sum(r["state"] != "active_acknowledged" for r in rows)
    head = "none" if not rows else f"{waiting} unacknowledged" + (" (qtsd ctl ack ALARM|all)" if waiting else "")
    lines = [f"  alarms         {head}"]
    for r in rows:
        when = f"raised t = {r['raised_t_s']:.0f} s" + (f", cleared t = {r['cleared_t_s']:.0f} s"
                                                       if r.get("cleared_t_s") is not None else "")
        lines.append(f"    {STATE_WORDS.get(r['state'], r['state'])}  {r['alarm']} ({when}): {r['detail']}")
    return lines


def run_ctl(args) -> int:
    if args.socket == "":
        raise QtsdError("--socket: an empty path; give the daemon's control socket, e.g. " + DEFAULT_SOCKET)
    path = args.socket if args.socket is not None else os.environ.get("QTSD_SOCKET") or DEFAULT_SOCKET
    reply = request(path, build_request(args))
    if not isinstance(reply, dict) or "ok" not in reply:
        raise QtsdError(f"{path}: unexpected reply {reply!r}")
    if args.json:
        print(json.dumps(reply, indent=2))
    elif reply["ok"] and args.op == "status":
        print(format_status(reply))
    elif reply["ok"] and args.op == "model":
        print(format_model(reply))
    elif reply["ok"] and args.op == "ack":
        print("acknowledged: " + ", ".join(reply["acknowledged"]) if reply["acknowledged"] else f"ok: {reply.get('note')}")
    elif reply["ok"]:
        print("ok: " + ", ".join(f"{k} {v}" for k, v in reply.items() if k != "ok"))
    if not reply["ok"]:
        raise QtsdError(reply.get("error", "refused"))
    return 0
