"""The one runner and what it is run with.

clock.py     the virtual clock (dry runs, rehearsals, campaigns) and the monotonic one (the daemon)
runner.py    the loop: operator -> scenario events -> cycle -> record -> commit -> observers
operator.py  the operator's state machine: modes, setpoints, experiments, trip resets (pure)
reconnect.py when to reopen a driver that failed: the back-off
metadata.py  the run's metadata, the same keys for every kind of run
"""
