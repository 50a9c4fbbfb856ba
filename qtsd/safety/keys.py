"""The names the safety layer gives the plant's parts, and its alarms' keys, in one place.

Pure. Tanks T1..T4, level channels h1..h4 (channel hn measures tank Tn), pumps A and B (ERRATA.md:
pump A feeds T1 and T4, pump B T3 and T2).
"""

from __future__ import annotations

TANKS = ("T1", "T2", "T3", "T4")
CHANNELS = ("h1", "h2", "h3", "h4")
PUMPS = ("A", "B")
