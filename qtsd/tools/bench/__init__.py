"""`qtsd bench`: every benchmark of qtsd, in one place. Figures (median, p99, ratios), never assertions.

controller.py  the controller step, the same QP in OSQP, the dry-run speed; `--drivers` (the C doubles)
dry_run.py     the simulated plant a period, a short run's fixed cost, a 6 h dry run with logging
recorder.py    `--recorder`: recording cost, log size per day, replay speed
loop.py        `--loop`: how well the daemon keeps its period, and its CPU at 4 s
live.py        `--live`: qtsd live's latency from a committed cycle to a Foxglove client and a page, its CPU at 4 s
campaign.py    `--campaign`: a dry run's speed in a campaign against a bare loop, 1 -> 2 workers, 1,000 runs
safety.py      `--safety`: the safety layer alone a cycle, replaying a dry run's calls to it
cli.py         `--cli`: wall time and memory of `qtsd --help`, `qtsd ctl --help`, `qtsd ctl status`, fresh processes
against.py     `--against REV`: the controller step, dry run and recorder against another revision, ratios
"""
