"""The peer of the executor's decision frame: Ruckig (PyPI `ruckig`), the jerk-limited
online trajectory generator used in industry, computing a complete time-optimal,
synchronised trajectory for the same machine: 31 DoF, range +-3.5, 1 unit/s, 4 units/s^2,
40 units/s^3 (the limits of `firmware_core::adversary`), from random states to random
targets.

    PYTHONPATH=.deps/python python3 firmware-core/benches/ruckig_peer.py --samples 5000

Ruckig runs online, as on a robot: each `update` with a new input computes the whole
trajectory and reports its own `calculation_duration` (the C++ time, microseconds). Prints
one JSON line with its percentiles and those of the wall time of the Python call.
`cargo xtask bench-compare executor` runs it next to `examples/tick_latency.rs`.
"""

import argparse
import json
import random
import time

import ruckig

DOFS = 31
RANGE = 3.5
V_MAX, A_MAX, J_MAX = 1.0, 4.0, 40.0


def percentiles(values):
    values = sorted(values)
    n = len(values)
    pick = lambda q: values[min(n - 1, int(q * n))]
    return {"p50": pick(0.5), "p99": pick(0.99), "max": values[-1], "samples": n}


def main():
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--samples", type=int, default=5000)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    rng = random.Random(args.seed)

    # Control cycle of the S1 frames (30 Hz); it does not change the calculation.
    otg = ruckig.Ruckig(DOFS, 1.0 / 30.0)
    inp = ruckig.InputParameter(DOFS)
    out = ruckig.OutputParameter(DOFS)
    inp.max_velocity = [V_MAX] * DOFS
    inp.max_acceleration = [A_MAX] * DOFS
    inp.max_jerk = [J_MAX] * DOFS

    calc_us, call_us, failed = [], [], 0
    for _ in range(args.samples):
        # A state inside the limits (a velocity that its acceleration cannot push past the
        # limit), a target at rest or moving, anywhere in the range.
        inp.current_position = [rng.uniform(-RANGE, RANGE) for _ in range(DOFS)]
        inp.current_velocity = [rng.uniform(-0.8, 0.8) * V_MAX for _ in range(DOFS)]
        inp.current_acceleration = [rng.uniform(-0.5, 0.5) * A_MAX for _ in range(DOFS)]
        inp.target_position = [rng.uniform(-RANGE, RANGE) for _ in range(DOFS)]
        inp.target_velocity = [rng.uniform(-0.5, 0.5) * V_MAX for _ in range(DOFS)]
        inp.target_acceleration = [0.0] * DOFS
        start = time.perf_counter()
        result = otg.update(inp, out)
        call_us.append((time.perf_counter() - start) * 1e6)
        if result not in (ruckig.Result.Working, ruckig.Result.Finished) or not out.new_calculation:
            failed += 1
            continue
        calc_us.append(out.calculation_duration)

    print(
        json.dumps(
            {
                "side": "ruckig",
                "dofs": DOFS,
                "failed": failed,
                "calculation_us": percentiles(calc_us),
                "call_us": percentiles(call_us),
            }
        )
    )


if __name__ == "__main__":
    main()
