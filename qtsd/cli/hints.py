"""What the command line says when a word is mistyped or a file is given in the wrong place.

`did you mean` for commands, choices and options (difflib, qtsd.errors.did_you_mean), and the kind of a
TOML file (configuration, scenario or campaign spec) recognised by its top-level keys, so that a scenario
given as a configuration is named as one with the option it belongs to.
"""

from __future__ import annotations

import argparse

from qtsd.errors import QtsdError, closest, did_you_mean

CONFIGURATION, SCENARIO, SPEC = "configuration", "scenario", "campaign spec"


class Parser(argparse.ArgumentParser):
    """argparse's parser, whose refusal of a choice (a command, a mode, a controller) names the close one."""

    def _check_value(self, action, value):
        # argparse's own check, with the hint added; Python 3.14's suggest_on_error does the same
        if action.choices is not None and value not in action.choices:
            choices = ", ".join(map(repr, action.choices))
            raise argparse.ArgumentError(action, f"invalid choice: {value!r}{did_you_mean(value, action.choices)} "
                                                 f"(choose from {choices})")
        super()._check_value(action, value)


def _subparser(parser: argparse.ArgumentParser, name: str | None) -> argparse.ArgumentParser | None:
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction) and name in action.choices:
            return action.choices[name]
    return None


def refuse_unknown_arguments(parser: argparse.ArgumentParser, args, extras: list[str]) -> None:
    """argparse's refusal of arguments nobody takes, by the (sub)command's own parser, with `did you mean`."""
    here = _subparser(parser, args.command) or parser
    deeper = _subparser(here, getattr(args, "op", None))  # qtsd ctl OP: its options, then ctl's
    last = deeper or here
    word = extras[0].split("=")[0]
    hint = ""
    if word.startswith("-"):
        hint = did_you_mean(word, [o for a in last._actions for o in a.option_strings])
        outer = {o: a for a in here._actions for o in a.option_strings} if deeper else {}
        option = word if word in outer else closest(word, outer)
        if not hint and option:
            action = outer[option]
            given = option if action.nargs == 0 else f"{option} {action.metavar or action.dest.upper()}"
            hint = (f"; `{option}` is an option of `{here.prog}`: give it before {args.op} "
                    f"(`{here.prog} {given} {args.op}`)")
    last.error(f"unrecognized arguments: {' '.join(extras)}{hint}")


def file_kind(path) -> str | None:
    """Configuration, scenario or campaign spec, by the file's top-level keys; None if it is not plainly one."""
    from qtsd.campaign.spec import SPEC_KEYS
    from qtsd.config import Config, load_toml
    from qtsd.scenario import Scenario

    try:
        keys = set(load_toml(path))
    except QtsdError:
        return None
    kinds = [kind for kind, known in ((CONFIGURATION, Config.model_fields), (SCENARIO, Scenario.model_fields),
                                      (SPEC, SPEC_KEYS)) if keys and keys <= set(known)]
    return kinds[0] if len(kinds) == 1 else None


# Per command: its TOML arguments, each as (dest, the kind it takes, how a user gives it).
TOML_ARGUMENTS = {
    "check": (("config", CONFIGURATION, "qtsd check {}"),),
    "sim": (("scenario", SCENARIO, "qtsd sim {}"), ("config", CONFIGURATION, "--config {}")),
    "compare": (("scenario", SCENARIO, "qtsd compare {}"), ("config", CONFIGURATION, "--config {}")),
    "run": (("config", CONFIGURATION, "qtsd run {}"), ("scenario", SCENARIO, "--scenario {}")),
    "rehearse": (("scenario", SCENARIO, "--scenario {}"), ("config", CONFIGURATION, "--config {}")),
    "plant": (("scenario", SCENARIO, "qtsd plant {}"), ("config", CONFIGURATION, "--config {}")),
    "bench": (("config", CONFIGURATION, "--config {}"),),
    "replay": (("config", CONFIGURATION, "--config {}"),),
    "campaign": (("spec", SPEC, "qtsd campaign {}"),),
}
# Where a kind goes when the command takes no argument of it.
ELSEWHERE = {CONFIGURATION: "qtsd check {}", SCENARIO: "qtsd sim {}", SPEC: "qtsd campaign {} --out DIR"}


def misplaced_file(args) -> str | None:
    """The message for a TOML file given where another kind is expected, or None: called on a refusal."""
    arguments = TOML_ARGUMENTS.get(args.command, ())
    for dest, expected, _ in arguments:
        path = getattr(args, dest, None)
        kind = file_kind(path) if path else None
        if kind is None or kind == expected:
            continue
        usage = next((how for _, k, how in arguments if k == kind), ELSEWHERE[kind])
        return f"{path}: this is a {kind}, not a {expected}; did you mean `{usage.format(path)}`?"
    return None
