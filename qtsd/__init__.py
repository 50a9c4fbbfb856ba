"""qtsd: offset-free MPC controller daemon for a laboratory quadruple-tank plant."""

__version__ = "0.1.0"

# The daemon's control socket unless service.socket_path says otherwise: here, at the ground of the layers,
# so that the configuration's default, the daemon, `qtsd ctl` and `qtsd live` name one path, and the
# client knows it without loading the configuration (pydantic, scipy).
DEFAULT_SOCKET_PATH = "/run/qtsd/control.sock"

# The environment that gives numpy's BLAS one thread. On the controller's 4x4 to 30x30 matrices
# OpenBLAS's thread pool costs more than it gives: its threads spin between calls, on the core the
# simulated plant, the recorder or a second worker wants, and under the unit's SCHED_FIFO they spin at
# the loop's priority. `qtsd` sets these before numpy loads unless the user has set them
# (qtsd.cli.main); campaign workers always run with them (qtsd.campaign.engine). Measured in
# docs/performance.md, "One BLAS thread".
ONE_BLAS_THREAD = {"OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
