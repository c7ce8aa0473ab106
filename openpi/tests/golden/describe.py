"""Decodes msgpack files with openpi's unpacker and prints what they hold, as JSON.

    PYTHONPATH=.deps/python-openpi python3 openpi/tests/golden/describe.py FILE

Top-level keys map to {"dtype", "shape", "values"} for numpy arrays, {"scalar", "dtype",
"value"} for numpy scalars, and the plain value otherwise. The `openpi` crate's tests
check that openpi reads the client's bytes as meant.
"""

import json
import sys

import numpy as np
from openpi_client import msgpack_numpy


def describe(value):
    if isinstance(value, np.ndarray):
        return {"dtype": value.dtype.str, "shape": list(value.shape), "values": value.astype(np.float64).ravel().tolist()}
    if isinstance(value, np.generic):
        return {"scalar": True, "dtype": value.dtype.str, "value": value.item()}
    if isinstance(value, dict):
        return {str(k): describe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [describe(v) for v in value]
    return value


with open(sys.argv[1], "rb") as f:
    print(json.dumps(describe(msgpack_numpy.unpackb(f.read())), sort_keys=True))
