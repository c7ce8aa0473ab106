"""Writes the golden msgpack files with openpi's own packer (openpi_client.msgpack_numpy).

    PYTHONPATH=.deps/python-openpi python3 openpi/tests/golden/generate.py [OUT_DIR]

OUT_DIR defaults to this folder. The `openpi` crate's tests decode these bytes, encode the
same content and compare byte for byte, and (with python present) run this script again
and compare its output with the tracked files.
"""

import os
import sys

import numpy as np
from openpi_client import msgpack_numpy


def request():
    # What the S1 client sends: state, one configured (zero-filled) image, the prompt and
    # the S1 fields, in the client's order. Values are exact in float32.
    return {
        "observation/state": np.arange(64, dtype=np.float32) / 8,
        "observation/image": np.zeros((4, 4, 3), dtype=np.uint8),
        "prompt": "toss the ball",
        "s1/episode": 3,
        "s1/seq": 2,
        "s1/frame": 12,
        "s1/seed": 77,
        "s1/committed": np.arange(6 * 31, dtype=np.float32).reshape(6, 31) / 64,
    }


def reply():
    # What a server answers: actions [H, D], an RL token, timing.
    return {
        "actions": np.arange(32 * 31, dtype=np.float32).reshape(32, 31) / 16,
        "rl_token": (np.arange(256, dtype=np.float32) - 128) / 128,
        "policy_timing": {"infer_ms": 10.5},
        "server_timing": {"infer_ms": 11.25, "prev_total_ms": 20.0},
    }


def dtypes():
    # Arrays and scalars of every dtype the client reads (or must refuse by kind).
    return {
        "f8": np.array([1.5, -2.0], dtype=np.float64),
        "f2": np.array([1.0, -2.0], dtype=np.float16),
        "be_f4": np.array([1.5, 3.0], dtype=">f4"),
        "u1": np.array([[1, 2], [3, 255]], dtype=np.uint8),
        "i8": np.array([-1, 2**40], dtype=np.int64),
        "b1": np.array([True, False]),
        "empty": np.zeros((0, 31), dtype=np.float32),
        "scalar_f4": np.float32(2.5),
        "scalar_i8": np.int64(-7),
        "scalar_b": np.bool_(True),
    }


def main():
    out = sys.argv[1] if len(sys.argv) > 1 else os.path.dirname(os.path.abspath(__file__))
    for name, build in [("request", request), ("reply", reply), ("dtypes", dtypes)]:
        with open(os.path.join(out, f"{name}.msgpack"), "wb") as f:
            f.write(msgpack_numpy.packb(build()))


if __name__ == "__main__":
    main()
