"""The simulated plant's runs: the dry run and the hardware-in-the-loop plant.

The simulated driver itself is drivers/sim.py (a driver like the others, chosen by configuration); the
scenario file it plays is qtsd/scenario.py, beside the configuration (the runtime reads it too).
dry_run.py   `qtsd sim`: the runner on a virtual clock against the simulated plant, and its summary
hil.py       `qtsd plant`: the simulated plant in real time behind emulated ADAM modules on a serial line
"""
