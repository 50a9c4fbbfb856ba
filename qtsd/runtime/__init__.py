"""The one runner and what it is run with.

The cycle record's table and the output modes are qtsd/record.py and qtsd/mode.py: the controller and
the safety layer, below the runtime, need them too.

cycle.py     one control cycle: read -> convert -> screen -> control -> safety -> write, a typed outcome
events.py    the /qtsd/event payloads as fields
clock.py     the virtual clock (dry runs, rehearsals, campaigns), the monotonic one (the daemon; paced when
             the simulated plant runs sped up) and the gauge of how long the loop was not running
runner.py    the loop: operator -> scenario events -> cycle -> record -> commit -> observers
operator.py  the operator's state machine: modes, setpoints, experiments, trip resets (pure)
commands.py  the control protocol: a request parsed and checked into a command (pure; the socket is service's)
reconnect.py when to reopen a driver that failed: the back-off
metadata.py  the run's metadata, the same keys for every kind of run
"""
