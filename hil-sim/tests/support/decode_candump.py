"""Decodes a `candump -L` log with the shipped DBC (cantools).

Usage: decode_candump.py DBC LOG. Prints one `SIG message signal min max` line per DBC
signal, then per log line `OK id name sig=value ...` or `ERR line: reason`.
"""
import sys

import cantools

db = cantools.database.load_file(sys.argv[1])
for m in db.messages:
    for s in m.signals:
        print(f"SIG {m.name} {s.name} {s.minimum} {s.maximum}")
with open(sys.argv[2]) as log:
    for line in log:
        line = line.strip()
        if not line:
            continue
        try:
            frame = line.split()[2]
            if "##" in frame:
                ident, rest = frame.split("##")
                data = bytes.fromhex(rest[1:])  # first nibble: FD flags
            else:
                ident, rest = frame.split("#")
                data = bytes.fromhex(rest)
            frame_id = int(ident, 16)
            msg = db.get_message_by_frame_id(frame_id)
            values = msg.decode(data, decode_choices=False, scaling=True)
            body = " ".join(f"{k}={v!r}" for k, v in values.items())
            print(f"OK {frame_id:x} {msg.name} {body}")
        except Exception as e:  # every failure is reported, none stops the log
            print(f"ERR {line}: {e!r}")
