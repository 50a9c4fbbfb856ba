"""Foxglove live: the log's channels on a Foxglove WebSocket server (the foxglove-sdk package).

Each channel is published as the log declares it: the same topic, message
encoding (json), schema name and JSON Schema, so Foxglove or Lichtblick
shows the live plant with the shipped layout (config/foxglove/qtsd-layout.json)
as it shows a log file. Messages go out as the JSON bytes the log holds,
stamped with their log time, so live and file plots share one time base.
The SDK keeps a bounded queue per client (``BACKLOG``): a slow client loses
its oldest messages, and one that stops reading is disconnected; the
follower never waits for a client.
"""

from __future__ import annotations

import foxglove

from qtsd.errors import QtsdError
from qtsd.live.follow import Channel, LogFile, LogMessage

BACKLOG = 256  # messages per client; the SDK drops the oldest beyond it


class FoxgloveLive:
    """The Foxglove WebSocket server of ``qtsd live``: the log's channels and messages, passed on as logged."""

    def __init__(self, host: str, port: int):
        self._context = foxglove.Context()
        try:
            self._server = foxglove.start_server(name="qtsd live", host=host, port=port, context=self._context,
                                                 message_backlog_size=BACKLOG)
        except Exception as e:  # the SDK raises its own error type for a port in use
            raise QtsdError(f"--listen {host}:{port}: cannot serve Foxglove there: {e}") from None
        self._channels: dict[str, tuple[Channel, foxglove.Channel]] = {}

    @property
    def port(self) -> int:
        return self._server.port

    def on_file(self, f: LogFile) -> None:
        """Advertise the file's channels; a channel whose schema changed (another qtsd) is advertised anew."""
        for topic, declared in f.channels.items():
            known = self._channels.get(topic)
            if known is not None and known[0] == declared:
                continue
            if known is not None:
                known[1].close()  # clients get an unadvertise for the old one
            schema = foxglove.Schema(name=declared.schema_name, encoding=declared.schema_encoding,
                                     data=declared.schema)
            channel = foxglove.Channel(topic, schema=schema, message_encoding=declared.message_encoding,
                                       context=self._context)
            self._channels[topic] = (declared, channel)

    def on_message(self, m: LogMessage) -> None:
        known = self._channels.get(m.topic)
        if known is not None:
            known[1].log(m.data, log_time=m.log_time_ns)

    def close(self) -> None:
        self._server.stop()
