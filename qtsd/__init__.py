"""qtsd: offset-free MPC controller daemon for a laboratory quadruple-tank plant."""

__version__ = "0.1.0"
