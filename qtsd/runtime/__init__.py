"""The one runner and what it is run with.

The cycle record's table and the output modes are qtsd/record.py and qtsd/mode.py: the controller and
the safety layer, below the runtime, need them too.

cycle.py     one control cycle in three phases: read (driver, conversion, screening) -> update (controller
             and safety decision, pure) -> write (outputs, latch, record), a typed outcome
latch.py     what the pump outputs are known to hold: the last acknowledged write, or unknown after a failed one
protocols.py the controller, the recorder and the clock the runner takes (typing.Protocol)
events.py    the /qtsd/event payloads as fields
clock.py     the virtual clock (dry runs, rehearsals, campaigns), the monotonic one (the daemon; paced when
             the simulated plant runs sped up) and the gauge of how long the loop was not running
runner.py    the loop: operator -> scenario events -> read, update, write -> log -> commit -> observers
operator.py  the operator's state machine: modes, setpoints, experiments, trip resets (pure)
commands.py  the control protocol: a request parsed and checked into a command (pure; the socket is service's)
reconnect.py when to reopen a driver that failed: the back-off
metadata.py  the run's metadata, the same keys for every kind of run
"""
