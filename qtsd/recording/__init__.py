"""The MCAP flight recorder and everything that reads its logs back.

The cycle record's table is qtsd/record.py (the controller fills its part); this package writes and reads it.
writer.py      one MCAP file: JSON messages, one JSON Schema per channel, a chunk per cycle
mcap_writer.py its records packed from the MCAP specification: mcap Writer's bytes with less Python a message
compiled_encoder.py  a cycle record's encoding as straight-line code compiled for its keys (regular cycles)
summary.py     the summary's chunk indexes read back from the file as it closes: no memory kept per chunk
rotation.py    the daemon's run directory: rotated files, retention, a full disk that never stops control;
               and the daemon's one file of --log FILE with the same promise
compaction.py  closed files rewritten with large chunks and a summary; repair of a killed file
logfile.py     an MCAP file walked record by record, keeping every chunk that can be read
tail.py        a file still being written, read record by record as it grows (qtsd live follows the log with it)
reader.py      one file or a run directory read back as one run, in either log form
"""
