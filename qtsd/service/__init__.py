"""The daemon (`qtsd run`): the OS shell around the runner, and what touches the world around it.

daemon.py          the shell: start-up checks, signals, the realtime scheduler, notify, the socket, stop
control_socket.py  the operator's Unix socket: line-delimited JSON, bounded, served between cycles
notify.py          sd_notify (READY, WATCHDOG, STATUS, STOPPING)
journal.py         structlog to stderr through a bounded queue: a broken journal never stops the loop
"""
