"""The `qtsd` command line. Every user-facing error is one line on stderr and exit status 2.

main.py  the `qtsd` command: its subcommands, each a thin call into the package that does the work
ctl.py   `qtsd ctl`: the operator's client for the daemon's control socket
hints.py `did you mean` for mistyped words, and a TOML file of the wrong kind named as what it is
lean.py  numpy.testing, numpy.f2py and the rest that scipy loads and no command reads, loaded on first use
"""
