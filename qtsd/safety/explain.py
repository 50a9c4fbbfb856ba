"""Why the pumps run as they do, in words, from one cycle record: the status, its replies and the page say it.

Pure. From the record's ``mode`` (what decided the outputs), ``trips`` (each stops the pumps
that feed its tank: qtsd.safety.layer.feeding_pumps), ``alarms`` (what put the plant in the
safe state), ``fault``, and the flows the pumps got against the flow limits. E.g.
"auto; pump A stopped by trip_blind:T4" where the mode alone would say "auto" over two
stopped pumps.
"""

from __future__ import annotations

import math

from qtsd.safety.keys import BLIND, AlarmKey
from qtsd.safety.layer import PUMPS, TANKS, feeding_pumps

# What puts the whole plant in the safe state besides the operator, as the record's alarms name it.
SAFE_CAUSES = ("model_gain_mismatch", "solver_fallback", "outputs_unconfirmed")
LIMIT_REL = 1e-9  # a flow within this fraction of a limit is at it (the clamp gives the limit itself)


def stopped_by_trips(trips, gamma_a: float, gamma_b: float) -> dict[int, list[str]]:
    """Per pump index, the latched trips (as the record names them) that stop it."""
    feeders = feeding_pumps(gamma_a, gamma_b)
    out: dict[int, list[str]] = {}
    for name in trips or ():
        tank = AlarmKey.parse(name).subject
        if tank in TANKS:
            for j in feeders[TANKS.index(tank)]:
                out.setdefault(j, []).append(name)
    return out


def at_limit(flow_m3s, flow_min_m3s: float, flow_max_m3s: float) -> str | None:
    """"max" or "min" when a running pump is at that flow limit; None otherwise (off, between, unknown)."""
    if flow_m3s is None or not math.isfinite(flow_m3s) or flow_m3s == 0.0:
        return None
    if flow_m3s >= flow_max_m3s * (1 - LIMIT_REL):
        return "max"
    if flow_m3s <= flow_min_m3s * (1 + LIMIT_REL):
        return "min"
    return None


def pump_story(record: dict, gamma_a: float, gamma_b: float, flow_min_m3s: float, flow_max_m3s: float) -> dict:
    """{"summary": one line, "pumps": per pump {"pump", "flow_m3s", "limit", "why"}} from a cycle record."""
    mode = str(record.get("mode"))
    flows = record.get("pump_flow_m3s") or [None, None]
    alarms = set(record.get("alarms") or ())
    stopped = stopped_by_trips(record.get("trips"), gamma_a, gamma_b)
    head = mode
    if mode == "hold":  # qtsd.safety.hold: the gain's sign is wrong, the controller is set aside
        head = "hold: model_gain_mismatch, the pumps hold the flows of the last measured steady state"
    elif mode == "safe_unconfirmed":
        head = "safe_unconfirmed: a write failed, the pump outputs are unknown"
    elif mode == "safe":
        causes = [c for c in SAFE_CAUSES if c in alarms]
        if record.get("fault"):
            causes.insert(0, str(record["fault"]))
        if not causes and all(key in alarms for key in BLIND):
            causes.append("no level channel is measured")
        head = "safe state" + (f" ({'; '.join(causes)})" if causes else "")
    pumps, notes = [], []
    for j, name in enumerate(PUMPS):
        q = flows[j] if j < len(flows) else None
        limit = at_limit(q, flow_min_m3s, flow_max_m3s)
        why = None
        if j in stopped and q == 0.0:
            why = f"stopped by {', '.join(stopped[j])}"
        elif limit is not None:
            why = f"at its {'upper' if limit == 'max' else 'lower'} flow limit"
        if why:
            notes.append(f"pump {name} {why}")
        pumps.append({"pump": name, "flow_m3s": q, "limit": limit, "why": why})
    return {"summary": "; ".join([head, *notes]), "pumps": pumps}
