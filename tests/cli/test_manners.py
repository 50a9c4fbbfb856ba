"""A command line with manners (issue 24), through the real `qtsd` command, as a user sees it.

Each refusal is one line on stderr naming what was wrong, exit status 2, no traceback: a file of the wrong
kind is named as what it is with the option it belongs to; a mistyped command, option, choice or key gets
`did you mean`; setpoints and events are numbered from 1 in errors as in campaign keys; a reader that
leaves (`| head -1`) ends the command quietly; a daemon refused for a busy socket leaves no log behind.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from qtsd.cli.main import main

ROOT = Path(__file__).resolve().parents[2]
CONFIG = ROOT / "config" / "sim.toml"
LAB = ROOT / "config" / "lab.toml"
SCENARIO = ROOT / "config" / "scenarios" / "paper-table2.toml"
SPEC = ROOT / "config" / "campaigns" / "gamma-noise.toml"
DRILL_LOG = ROOT / "tests" / "data" / "qtsd-0.1.0-drill.mcap"


def refused(capsys, argv) -> str:
    """The one line of a refusal by `qtsd ARGV` (exit status 2, no traceback)."""
    assert main([str(a) for a in argv]) == 2
    out, err = capsys.readouterr()
    assert "Traceback" not in err and err.count("\n") == 1, err
    assert err.startswith(f"qtsd {argv[0]}: "), err
    return err.strip()


def argparse_refusal(capsys, argv) -> str:
    """argparse's refusal: its usage, then one error line, exit status 2 (argparse's own convention)."""
    with pytest.raises(SystemExit) as e:
        main([str(a) for a in argv])
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err and err.startswith("usage: qtsd"), err
    return err.strip().splitlines()[-1]


# --- a file of the wrong kind -------------------------------------------------------------------


@pytest.mark.parametrize("argv, kind, meant", [
    (["check", SCENARIO], "scenario", f"qtsd sim {SCENARIO}"),
    (["check", SPEC], "campaign spec", f"qtsd campaign {SPEC} --out DIR"),
    (["sim", CONFIG], "configuration", f"--config {CONFIG}"),
    (["sim", "--config", SCENARIO], "scenario", f"qtsd sim {SCENARIO}"),
    (["compare", CONFIG, "--out", "OUT"], "configuration", f"--config {CONFIG}"),
    (["run", SCENARIO], "scenario", f"--scenario {SCENARIO}"),
    (["run", "--scenario", CONFIG], "configuration", f"qtsd run {CONFIG}"),
    (["rehearse", "drain-a2", "--log", "OUT.mcap", "--scenario", CONFIG], "configuration", f"--config {CONFIG}"),
    (["rehearse", "drain-a2", "--log", "OUT.mcap", "--config", SCENARIO], "scenario", f"--scenario {SCENARIO}"),
    (["plant", CONFIG, "--pty"], "configuration", f"--config {CONFIG}"),
    (["plant", "--config", SCENARIO, "--pty"], "scenario", f"qtsd plant {SCENARIO}"),
    (["bench", "--config", SCENARIO], "scenario", f"qtsd sim {SCENARIO}"),
    (["replay", DRILL_LOG, "--config", SCENARIO], "scenario", f"qtsd sim {SCENARIO}"),
    (["campaign", CONFIG, "--out", "OUT"], "configuration", f"qtsd check {CONFIG}"),
    (["campaign", SCENARIO, "--out", "OUT"], "scenario", f"qtsd sim {SCENARIO}"),
    (["sim", SPEC], "campaign spec", f"qtsd campaign {SPEC} --out DIR"),
], ids=lambda v: " ".join(map(str, v))[:60] if isinstance(v, list) else None)
def test_a_file_of_the_wrong_kind_is_named_with_where_it_belongs(capsys, tmp_path, monkeypatch, argv, kind, meant):
    monkeypatch.chdir(tmp_path)  # OUT and OUT.mcap: never written, since the file is refused first
    err = refused(capsys, argv)
    assert f": this is a {kind}, not a " in err and f"did you mean `{meant}`?" in err, err
    assert not list(tmp_path.iterdir())


def test_a_file_of_the_right_kind_keeps_its_own_error(capsys, tmp_path):
    bad = tmp_path / "bad-scenario.toml"
    bad.write_text("duration_s = -1\n")
    err = refused(capsys, ["sim", bad])
    assert "`duration_s` = -1" in err and "did you mean" not in err


@pytest.mark.parametrize("key, other", [("scenario", "config"), ("config", "scenario")])
def test_a_campaign_whose_base_documents_are_swapped_says_which_is_which(capsys, tmp_path, key, other):
    spec = tmp_path / "spec.toml"
    given = CONFIG if key == "scenario" else SCENARIO
    spec.write_text(f'{key} = "{given}"\n')
    err = refused(capsys, ["campaign", spec, "--out", tmp_path / "out"])
    assert f"`{key}` = '{given}' is a" in err and f"did you mean `{other} = '{given}'`?" in err, err
    assert not (tmp_path / "out").exists()


# --- did you mean -------------------------------------------------------------------------------


@pytest.mark.parametrize("argv, hint", [
    (["chek", "x.toml"], "invalid choice: 'chek'; did you mean `check`?"),
    (["sim", "--lgo", "x.mcap"], "unrecognized arguments: --lgo; did you mean `--log`?"),
    (["sim", "--controller", "lqrr"], "invalid choice: 'lqrr'; did you mean `lqr`?"),
    (["ctl", "stauts"], "invalid choice: 'stauts'; did you mean `status`?"),
    (["ctl", "mode", "atuo"], "invalid choice: 'atuo'; did you mean `auto`?"),
    (["rehearse", "drain-A2", "--log", "x"], "did you mean `drain-a2`?"),
    (["ctl", "setpoint", "0.1", "0.07", "--jsno"], "`--json` is an option of `qtsd ctl`: give it before setpoint "
                                                    "(`qtsd ctl --json setpoint`)"),
    (["ctl", "status", "--socket", "/run/x"], "`--socket` is an option of `qtsd ctl`: give it before status "
                                              "(`qtsd ctl --socket SOCKET status`)"),
])
def test_a_mistyped_command_option_or_choice_gets_did_you_mean(capsys, argv, hint):
    assert hint in argparse_refusal(capsys, argv)


def test_a_word_close_to_nothing_gets_no_guess(capsys):
    line = argparse_refusal(capsys, ["sim", "--zzzzzz"])
    assert line.endswith("unrecognized arguments: --zzzzzz") and "did you mean" not in line


@pytest.mark.parametrize("text, hint", [
    ("[controler]\nperiod_s = 4\n", "unknown key `controler`; did you mean `controller`?"),
    ("[controller]\nhorizn = 10\n", "unknown key `controller.horizn`; did you mean `controller.horizon`?"),
    ('[driver]\nkind = "adam"\nportt = "/dev/ttyUSB0"\n', "unknown key `driver.portt`; did you mean `driver.port`?"),
    ('[driver]\nkind = "adamm"\n', "unknown driver kind; use one of sim, daqnavi, comedi, adam; did you mean `adam`?"),
])
def test_a_mistyped_configuration_key_gets_did_you_mean(capsys, tmp_path, text, hint):
    path = tmp_path / "c.toml"
    path.write_text(text)
    assert hint in refused(capsys, ["check", path])


SETPOINTS = """
[[setpoint]]
at_s = 0
h2_m = 0.09
h4_m = 0.07
[[setpoint]]
at_s = 100
h2_m = {second}
h4_m = 0.07
"""
EVENTS = """
[[event]]
kind = "sensor_open"
at_s = 10
channel = 2
duration_s = 5
[[event]]
kind = "leak"
at_s = 10
tank = 2
area_m2 = 1e-6
[[event]]
kind = "leak"
at_s = 20
tank = 2
{field} = 1e-6
"""


@pytest.mark.parametrize("text, hint", [
    ("[plant]\ngama_a = 0.3\n", "unknown key `plant.gama_a`; did you mean `plant.gamma_a`?"),
    (SETPOINTS.format(second="0.1").replace("h4_m = 0.07\n[[", "h4_m = 0.07\nh2m = 1\n[[", 1),
     "unknown key `setpoint.1.h2m`; did you mean `setpoint.1.h2_m`?"),
    (EVENTS.format(field="aera_m2"), "unknown key `event.leak.2.aera_m2`; did you mean `event.leak.2.area_m2`?"),
    ('[[event]]\nkind = "lek"\nat_s = 1\n', "`event.1.kind` = 'lek': unknown kind"),
])
def test_a_mistyped_scenario_key_gets_did_you_mean_numbered_as_a_campaign_key(capsys, tmp_path, text, hint):
    path = tmp_path / "s.toml"
    path.write_text(text)
    err = refused(capsys, ["sim", path])
    assert hint in err, err
    if "lek" in text:
        assert err.endswith("did you mean `leak`?")


def test_the_second_setpoint_is_setpoint_2_in_a_scenario_error_and_in_a_campaign_key(capsys, tmp_path):
    """One numbering: the campaign key table (docs/campaigns.md) says `setpoint.N.NAME` is the N-th entry from 1."""
    scenario = tmp_path / "s.toml"
    scenario.write_text(SETPOINTS.format(second="-0.1"))
    assert "`setpoint.2.h2_m` = -0.1: Input should be greater than 0" in refused(capsys, ["sim", scenario])
    scenario.write_text(SETPOINTS.format(second="0.1"))
    spec = tmp_path / "spec.toml"
    spec.write_text(f'scenario = "{scenario}"\n[grid]\n"setpoint.2.h2_m" = [-0.1]\n')
    err = refused(capsys, ["campaign", spec, "--out", tmp_path / "out"])
    assert '"setpoint.2.h2_m" = -0.1' in err and "`setpoint.2.h2_m` = -0.1" in err, err
    spec.write_text(f'scenario = "{scenario}"\n[grid]\n"setpoint.2.h2m" = [0.1]\n')
    assert "did you mean `setpoint.2.h2_m`?" in refused(capsys, ["campaign", spec, "--out", tmp_path / "out"])


def test_the_second_leak_is_event_leak_2_in_a_scenario_error_and_in_a_campaign_key(capsys, tmp_path):
    scenario = tmp_path / "s.toml"
    scenario.write_text(EVENTS.format(field="area_m2").replace("at_s = 20", "at_s = -20"))
    assert "`event.leak.2.at_s` = -20" in refused(capsys, ["sim", scenario])
    scenario.write_text(EVENTS.format(field="area_m2"))
    spec = tmp_path / "spec.toml"
    spec.write_text(f'scenario = "{scenario}"\n[grid]\n"event.leak.2.at_s" = [-20]\n')
    err = refused(capsys, ["campaign", spec, "--out", tmp_path / "out"])
    assert '"event.leak.2.at_s" = -20' in err and "`event.leak.2.at_s` = -20" in err, err


@pytest.mark.parametrize("spec_text, hint", [
    ("samles = 3\n", "unknown key `samles`; a spec has scenario, config, samples, seed, grid, random; "
                     "did you mean `samples`?"),
    ('[grid]\n"plnat.gamma_a" = [0.2]\n', "did you mean `plant`?"),
    ('[random]\n"plant.gamma_a" = { unifrom = [0.1, 0.2] }\n', "unknown field `unifrom`"),
    ('[grid]\n"plant.gama_a" = [0.2]\n', "unknown key `plant.gama_a`; did you mean `plant.gamma_a`?"),
    ('[grid]\n"controller.horizn" = [10]\n', "unknown key `controller.horizn`; did you mean `controller.horizon`?"),
    ('scenario = "{leaks}"\n[grid]\n"event.laek.area_m2" = [1e-6]\n',
     "the base scenario has 0 event(s) of kind 'laek'; did you mean `event.leak`?"),
])
def test_a_mistyped_campaign_key_gets_did_you_mean(capsys, tmp_path, spec_text, hint):
    leaks = tmp_path / "leaks.toml"
    leaks.write_text(EVENTS.format(field="area_m2"))
    spec = tmp_path / "spec.toml"
    spec.write_text(spec_text.replace("{leaks}", str(leaks)))
    err = refused(capsys, ["campaign", spec, "--out", tmp_path / "out"])
    assert hint in err, err
    if "unifrom" in spec_text:
        assert err.endswith("did you mean `uniform`?")


# --- a reader that leaves -----------------------------------------------------------------------


def _qtsd_into_a_closed_pipe(argv) -> subprocess.CompletedProcess:
    """`qtsd ARGV` whose stdout is a pipe that nobody reads any more (the reader has exited)."""
    read_end, write_end = os.pipe()
    os.close(read_end)
    try:
        return subprocess.run([sys.executable, "-m", "qtsd.cli", *map(str, argv)], stdout=write_end,
                              stderr=subprocess.PIPE, text=True, timeout=120, cwd=ROOT,
                              env=dict(os.environ, PYTHONPATH=str(ROOT), OPENBLAS_NUM_THREADS="1"))
    finally:
        os.close(write_end)


@pytest.mark.slow
def test_check_into_head_prints_its_first_line_and_nothing_on_stderr():
    """`qtsd check CONFIG | head -1` under bash's pipefail: as coreutils' own `seq | head -1`, status 141."""
    def shell(command):
        return subprocess.run(["bash", "-o", "pipefail", "-c", command], capture_output=True, text=True,
                              timeout=120, cwd=ROOT, env=dict(os.environ, PYTHONPATH=str(ROOT)))

    reference = shell("seq 1 1000000 | head -1")
    assert (reference.returncode, reference.stderr) == (141, "")
    r = shell(f"{sys.executable} -m qtsd.cli check {LAB} | (sleep 1; head -1)")  # head reads when qtsd has written
    first = subprocess.run([sys.executable, "-m", "qtsd.cli", "check", str(LAB)], capture_output=True, text=True,
                           cwd=ROOT, env=dict(os.environ, PYTHONPATH=str(ROOT))).stdout.splitlines()[0]
    assert r.stdout.splitlines() == [first] and r.stderr == ""
    assert r.returncode in (0, reference.returncode)  # 0 when all of it fitted in the pipe before head left


@pytest.mark.slow
@pytest.mark.parametrize("argv", [
    ["check", LAB], ["export", DRILL_LOG, "--csv", "{tmp}"], ["replay", DRILL_LOG], ["sim", "--config", CONFIG],
], ids=lambda v: " ".join(map(str, v[:1])) + (" " + str(v[1])[-12:] if len(v) > 1 else ""))
def test_every_command_that_prints_exits_quietly_when_its_reader_has_gone(tmp_path, argv):
    r = _qtsd_into_a_closed_pipe([str(a).replace("{tmp}", str(tmp_path / "csv")) for a in argv])
    assert r.stderr == "" and r.returncode == 141, r.stderr


@pytest.mark.slow
@pytest.mark.parametrize("argv", [["--help"], ["ctl", "--help"], ["campaign", "--help"]])
def test_help_into_a_reader_that_has_gone_is_quiet(argv):
    # argparse writes its help and ignores the OSError itself (Lib/argparse.py, _print_message): status 0
    r = _qtsd_into_a_closed_pipe(argv)
    assert r.stderr == "" and r.returncode in (0, 141), r.stderr


def test_a_broken_pipe_that_is_not_stdout_is_an_error_that_is_said(capsys, monkeypatch):
    """Only a reader of stdout that left is quiet: a socket or a child's pipe that breaks is said, exit 2."""
    import errno

    import qtsd.tools.check

    def breaks(*_):
        raise BrokenPipeError(errno.EPIPE, "Broken pipe")

    monkeypatch.setattr(qtsd.tools.check, "describe", breaks)
    assert refused(capsys, ["check", LAB]) == "qtsd check: Broken pipe"


# --- a daemon refused for a busy socket ---------------------------------------------------------


@pytest.mark.slow
def test_a_start_refused_for_a_busy_socket_leaves_no_log_behind(tmp_path):
    from helpers.service_harness import DaemonProcess

    first = DaemonProcess(tmp_path, speed=10.0)
    try:
        first.wait_ready(60)
        for log_args, left in ((["--log", str(tmp_path / "second.mcap")], tmp_path / "second.mcap"),
                               (["--log-dir", str(tmp_path / "second")], tmp_path / "second")):
            r = subprocess.run([sys.executable, "-m", "qtsd.cli", "run", "--socket", str(first.socket), *log_args],
                               capture_output=True, text=True, timeout=120, cwd=tmp_path,
                               env=dict(os.environ, PYTHONPATH=str(ROOT), OPENBLAS_NUM_THREADS="1"))
            assert r.returncode == 2 and r.stderr.strip().splitlines() == [
                f"qtsd run: control socket {first.socket}: another qtsd is already serving it"], r.stderr
            assert not left.exists() or not list(left.rglob("*.mcap")), list(left.rglob("*"))
        assert first.ctl({"cmd": "status"})["ok"]  # the first one serves on, its socket kept
    finally:
        first.stop()
