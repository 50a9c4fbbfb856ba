"""`qtsd bench --safety`: the safety layer alone, a cycle at a time, replaying what a dry run asked of it.

A dry run of the weekend scenario's first WEEKEND_CYCLES cycles (config/scenarios/weekend.toml: the
Table II mismatch, 0.5 mm noise, the MPC) is run once with a layer that keeps a copy of every call
the cycle makes to it (screen, track_blind, settle, decide, set_alarm, take_events; the reads of
``restarted``, ``alarms`` and the register's unacknowledged ones as the cycle makes them). Those calls
are then replayed REPLAYS times into a fresh layer each, and every cycle's time is the fastest of its
REPLAYS: a cycle that the machine's load delayed once is not counted against the layer. Printed: the
median and p99 over the cycles, the Python calls a cycle (cProfile: the figure load cannot move), and
whether every replay answered as the dry run's layer did (the decisions, the screened levels, the events).
Figures only; nothing is asserted.
"""

from __future__ import annotations

import copy
import cProfile
import os
import pstats
import time
import warnings
from pathlib import Path

import numpy as np

import qtsd.safety.layer as layer_module
from qtsd.config import Config, parse_config
from qtsd.safety.layer import SafetyLayer
from qtsd.scenario import load_scenario
from qtsd.sim.dry_run import run_scenario

WEEKEND = Path(__file__).resolve().parents[3] / "config" / "scenarios" / "weekend.toml"
WEEKEND_CYCLES = 3600  # four hours at 4 s: the weekend's first fault comes at 6 h
REPLAYS = 5
CALLED = ("screen", "track_blind", "settle", "decide", "set_alarm", "take_events", "forget_levels")


def _recording_layer(calls: list):
    """A SafetyLayer that keeps (method, args, kwargs, answer) of every call the cycle makes."""

    class Recording(SafetyLayer):
        """The layer, keeping a copy of each call the cycle makes to it."""

        depth = 0  # the cycle's calls only, not the layer's own (decide calls take_events)

    def wrap(name):
        method = getattr(SafetyLayer, name)

        def recorded(self, *args, **kwargs):
            if self.depth:
                return method(self, *args, **kwargs)
            kept = copy.deepcopy((args, kwargs))  # before the call: what the layer was given
            self.depth += 1
            try:
                answer = method(self, *args, **kwargs)
            finally:
                self.depth -= 1
            calls.append((name, *kept, repr(answer)))
            return answer
        return recorded

    for name in CALLED:
        setattr(Recording, name, wrap(name))
    return Recording


def record_calls(config: Config, cycles: int = WEEKEND_CYCLES) -> list[list[tuple]]:
    """The calls of ``cycles`` cycles of the weekend's dry run, one list a cycle (each ends in take_events)."""
    scenario = load_scenario(WEEKEND).model_copy(update={"duration_s": cycles * config.controller.period_s})
    calls: list = []
    layer_module.SafetyLayer = _recording_layer(calls)  # the dry runner builds its layer by this name
    try:
        with warnings.catch_warnings():  # a short run's summary (its last hour) is not what this measures
            warnings.simplefilter("ignore", RuntimeWarning)
            run_scenario(scenario, config, "mpc")
    finally:
        layer_module.SafetyLayer = SafetyLayer
    by_cycle, cycle = [], []
    for call in calls:
        cycle.append(call)
        if call[0] == "take_events":
            by_cycle.append(cycle)
            cycle = []
    return by_cycle


def _bound(layer: SafetyLayer, by_cycle) -> list[list[tuple]]:
    """The calls bound to ``layer``, on a copy of what they were given (the layer may keep it)."""
    return [[(getattr(layer, name), name, args, kwargs) for name, args, kwargs, _ in c]
            for c in copy.deepcopy(by_cycle)]


def _cycle(layer: SafetyLayer, calls) -> list:
    """One cycle's calls, and the reads of the layer's state the cycle makes between them."""
    answers = []
    for method, name, args, kwargs in calls:
        if name == "take_events":  # the record's alarms and unacknowledged come first (qtsd.runtime.cycle.write)
            sorted(layer.alarms)
            layer.register.unacknowledged()
        answers.append(method(*args, **kwargs))
        if name == "track_blind":
            layer.restarted  # noqa: B018 - the cycle reads it here (qtsd.runtime.cycle.read)
    return answers


def _replay(config: Config, by_cycle) -> tuple[list[float], bool]:
    """One replay into a fresh layer: each cycle's seconds, and whether every answer was the dry run's."""
    layer = SafetyLayer(config)
    seconds, answers, timer = [], [], time.perf_counter
    for calls in _bound(layer, by_cycle):
        started = timer()
        answers.append(_cycle(layer, calls))
        seconds.append(timer() - started)
    same = all(repr(a) == call[3] for got, cycle in zip(answers, by_cycle) for a, call in zip(got, cycle))
    return seconds, same


def calls_a_cycle(config: Config, by_cycle) -> float:
    """Python calls a cycle (cProfile, builtins included): the layer's, and the cycle's reads of its state."""
    layer = SafetyLayer(config)
    bound = _bound(layer, by_cycle)
    profile = cProfile.Profile()
    profile.enable()
    for calls in bound:
        _cycle(layer, calls)
    profile.disable()
    # less _cycle itself and its list's appends: the replay's, not the layer's
    return pstats.Stats(profile).total_calls / len(bound) - 1 - sum(map(len, bound)) / len(bound)


def run_safety_bench(cycles: int = WEEKEND_CYCLES, replays: int = REPLAYS) -> None:
    config = parse_config({})
    print(f"qtsd bench --safety: the safety layer alone, replaying the first {cycles} cycles of {WEEKEND.name}'s "
          f"dry run; a cycle's time is the fastest of {replays} replays")
    print(f"conditions at start: load average {os.getloadavg()[0]:.2f}, {os.cpu_count()} CPUs, "
          f"OPENBLAS_NUM_THREADS={os.environ.get('OPENBLAS_NUM_THREADS', 'unset')}")
    by_cycle = record_calls(config, cycles)
    runs = [_replay(config, by_cycle) for _ in range(replays)]
    fastest = np.min([r[0] for r in runs], axis=0) * 1e6
    print(f"safety layer a cycle ({len(by_cycle)} cycles): median {np.median(fastest):7.1f} us   "
          f"p99 {np.percentile(fastest, 99):7.1f} us")
    print(f"Python calls a cycle (cProfile): {calls_a_cycle(config, by_cycle):.1f}")
    print(f"every replay answered as the dry run's layer did: {'yes' if all(r[1] for r in runs) else 'NO'}")
    print(f"conditions at end: load average {os.getloadavg()[0]:.2f}")
