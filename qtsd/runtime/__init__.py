"""The one runner and what it is run with.

cycle.py     one control cycle in three phases: read (driver, conversion, screening) -> update (controller
             and safety decision, pure) -> write (outputs, latch, record), a typed outcome
latch.py     what the pump outputs are known to hold: the last acknowledged write, or unknown after a failed one
protocols.py the controller, the recorder and the clock the runner takes (typing.Protocol)
record.py    the /qtsd/cycle record field by field: its schema, its vectors, the controller's part
events.py    the /qtsd/event payloads as fields
mode.py      the output modes (Mode)
clock.py     the virtual clock (dry runs, rehearsals, campaigns), the monotonic one (the daemon; paced when
             the simulated plant runs sped up) and the gauge of how long the loop was not running
runner.py    the loop: operator -> scenario events -> read, update, write -> log -> commit -> observers
operator.py  the operator's state machine: modes, setpoints, experiments, trip resets (pure)
reconnect.py when to reopen a driver that failed: the back-off
metadata.py  the run's metadata, the same keys for every kind of run
"""
