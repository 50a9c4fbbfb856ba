"""The simulated plant's runs: scenarios, the dry run, and the hardware-in-the-loop plant.

The simulated driver itself is drivers/sim.py (a driver like the others, chosen by configuration).
scenario.py  a scenario file: the plant's truth, setpoints over time and events
dry_run.py   `qtsd sim`: the runner on a virtual clock against the simulated plant, and its summary
hil.py       `qtsd plant`: the simulated plant in real time behind emulated ADAM modules on a serial line
"""
