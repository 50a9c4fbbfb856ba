"""Stand-in log reader until qtsd.logs (branch `recorder`) is merged; same shape of Run.

Reads one complete MCAP file with the official reader. To be replaced by
``from qtsd.logs import read_run``.
"""

from __future__ import annotations

import json
import math
import struct
from dataclasses import dataclass, field
from pathlib import Path

from mcap.exceptions import McapError
from mcap.reader import make_reader

from ..config import Config, parse_config
from ..errors import QtsdError
from ..recorder import NULLABLE


@dataclass
class Run:
    metadata: dict[str, str]
    config: Config
    files: list[Path]
    truncated: bool = False
    cycles: list[dict] = field(default_factory=list)
    events: list[dict] = field(default_factory=list)
    plant: list[dict] = field(default_factory=list)


def read_run(path) -> Run:
    path = Path(path)
    topics = {"/qtsd/cycle": [], "/qtsd/event": [], "/qtsd/sim/plant": []}
    try:
        with path.open("rb") as f:
            reader = make_reader(f)
            metadata = {}
            for m in reader.iter_metadata():
                if m.name == "qtsd":
                    metadata = dict(m.metadata)
            for _, channel, message in reader.iter_messages():
                if channel.topic in topics:
                    msg = json.loads(message.data)
                    for key in NULLABLE:
                        if isinstance(msg.get(key), list):
                            msg[key] = [math.nan if v is None else v for v in msg[key]]
                    topics[channel.topic].append(msg)
    except FileNotFoundError:
        raise QtsdError(f"{path}: no such file") from None
    except (McapError, ValueError, EOFError, OSError, struct.error) as e:
        raise QtsdError(f"{path}: not a readable MCAP log: {e}") from None
    if "config" not in metadata:
        raise QtsdError(f"{path}: not a qtsd log (no qtsd metadata with the configuration)")
    config = parse_config(json.loads(metadata["config"]), f"{path} (recorded configuration)")
    return Run(metadata, config, [path], False, topics["/qtsd/cycle"], topics["/qtsd/event"],
               topics["/qtsd/sim/plant"])
