"""The plant as the controller and the simulator both see it: pure functions, SI units, no I/O.

physics.py  eq. (1), its steady state (5) and linear model (9) (rows 2 and 4 as in ERRATA.md)
signals.py  volts <-> loop currents <-> levels (NAMUR NE43) and flows <-> pump voltages
"""
