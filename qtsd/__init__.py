"""qtsd: offset-free MPC controller daemon for a laboratory quadruple-tank plant."""

__version__ = "0.1.0"

# The daemon's control socket unless service.socket_path says otherwise: here, at the ground of the layers,
# so that the configuration's default, the daemon, `qtsd ctl` and `qtsd live` name one path, and the
# client knows it without loading the configuration (pydantic, scipy).
DEFAULT_SOCKET_PATH = "/run/qtsd/control.sock"
