"""The safety layer: the last word on what reaches the pumps. Pure: no I/O, no clock.

layer.py     the facade: the parts composed in one place, run after the controller every cycle
sensors.py   sensor screening of the four channels: what they share (last good levels, eq. (1)'s prediction)
channel.py   one channel's screening: NE43 status, stuck, the return checks, the jump check, composed
stuck.py     a stuck transmitter: a raw reading that repeats while eq. (1) says the level moved
plausible.py physics plausibility: a jump eq. (1) cannot explain, and a returning channel's 3 checks
trips.py     high-high trips (latched), blind interlocks (released on a measured level), level alarms
clamp.py     the output clamp: flow limits, 0 for a pump off, the safe flows
validity.py  the gain check in the loop: its latch and its graded response (auto only)
blind.py     the blind-time budget: how long a tank no transmitter sees may still be fed
gain.py      the model-validity check: the sign of the split's determinant, measured from levels and flows
hold.py      model_gain_mismatch's graded response: hold the flows of the last measured steady state
alarms.py    the alarm register: each alarm's ISA-18.2 state, and the events of its changes
keys.py      the names of tanks, channels and pumps, and the alarms' keys
explain.py   why the pumps run as they do, in words, from a cycle record (the status and the page)
"""
