"""Benchmark one estimation frame (sensors, UKF, AUKF) against one raw JSBSim c172p step.

Usage::

    /work/venv/bin/python tools/bench_estimation.py [--frames 4000] [--repeats 7] [--json]

Every figure is the minimum over repeats of the mean cost per frame, measured in this one
process, so the ratios to the JSBSim step are what the closed loop sees. The filter's cost
does not depend on the model's values, so a synthetic light-aircraft model is used.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import tempfile
import time

import numpy as np


def jsbsim_step_us(frames: int, repeats: int) -> float:
    """Microseconds of one raw fdm.run() of the trimmed c172p (the brief's recipe)."""
    import jsbsim

    class Quiet(jsbsim.FGLogger):
        """Drops JSBSim's banner and messages, so that --json output stays parseable."""

        def set_level(self, level):
            pass

        def file_location(self, filename, line):
            pass

        def message(self, message):
            pass

        def format(self, format):
            pass

        def flush(self):
            pass

    jsbsim.set_logger(Quiet())
    with tempfile.TemporaryDirectory() as folder:
        cwd = os.getcwd()
        os.chdir(folder)  # JSBSim may write files into the working directory
        try:
            fdm = jsbsim.FGFDMExec(None)
            fdm.set_debug_level(0)
            fdm.load_model("c172p")
            fdm["ic/h-sl-ft"] = 5000
            fdm["ic/vc-kts"] = 100
            fdm.run_ic()
            fdm["propulsion/set-running"] = -1
            fdm.do_trim(1)
            best = math.inf
            for _ in range(repeats):
                t0 = time.perf_counter()
                for _ in range(frames):
                    fdm.run()
                best = min(best, (time.perf_counter() - t0) / frames)
        finally:
            os.chdir(cwd)
    return best * 1e6


def light_aircraft():
    """A Navion-class longitudinal model at 170 ft/s (as in tests/test_ukf.py)."""
    g, u0, th0 = 32.174, 170.0, 0.02
    w0 = u0 * math.tan(th0)
    F = np.array([
        [-0.045, 0.036, -w0, -g * math.cos(th0), 0.0],
        [-0.369, -2.02, u0, -g * math.sin(th0), 0.0],
        [0.0019, -0.0397, -2.917, 0.0033, 0.0],
        [0.0, 0.0, 1.0, 0.0, 0.0],
        [math.sin(th0), -math.cos(th0), 0.0, u0, 0.0],
    ])
    G = np.array([[0.0, 6.0], [-11.27, 0.0], [-4.69, 0.0], [0.0, 0.0], [0.0, 0.0]])
    return F, G, np.array([u0, w0, 0.0, th0, 5000.0]), np.array([-0.05, 0.6])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=4000)
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    args = parser.parse_args()

    t0 = time.perf_counter()
    from autopilot.estimation.aukf import AdaptiveUnscentedKalmanFilter
    from autopilot.estimation.sensors import SensorModel
    from autopilot.bench import benchmark_frame_us
    from autopilot.estimation.ukf import UnscentedKalmanFilter
    import_s = time.perf_counter() - t0

    F, G, x_trim, u_trim = light_aircraft()
    sigma = {"q_rad_s": 0.005, "theta_rad": 0.005, "vt_fps": 1.0, "h_ft": 3.0}
    sensors = SensorModel(sigma=sigma, rng=np.random.default_rng(0), dt_s=1 / 120)
    kwargs = dict(dt_s=1 / 120, x_trim=x_trim, u_trim=u_trim,
                  P0=np.diag([1.0, 1.0, 1e-4, 1e-4, 9.0]),
                  Q=np.diag([0.05, 0.05, 0.002, 1e-4, 0.02]) ** 2, R=sensors.R)
    ukf = UnscentedKalmanFilter(F, G, **kwargs)
    aukf = AdaptiveUnscentedKalmanFilter(F, G, **kwargs)
    reference = AdaptiveUnscentedKalmanFilter(F, G, **kwargs, compiled=False)

    # First calls load the numba kernels from the cache (or compile them, if it is empty).
    t0 = time.perf_counter()
    z = sensors.measure(x_trim)
    ukf.step(z, u_trim)
    aukf.step(z, u_trim)
    first_call_s = time.perf_counter() - t0

    best = math.inf
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        for _ in range(args.frames):
            sensors.measure(x_trim)
        best = min(best, (time.perf_counter() - t0) / args.frames)
    results = {
        "jsbsim_c172p_step_us": jsbsim_step_us(args.frames, args.repeats),
        "sensor_measure_us": best * 1e6,
        "ukf_frame_us": benchmark_frame_us(ukf, frames=args.frames, repeats=args.repeats),
        "aukf_frame_us": benchmark_frame_us(aukf, frames=args.frames, repeats=args.repeats),
        "aukf_reference_frame_us": benchmark_frame_us(reference, frames=200, repeats=2),
        "import_s": import_s,
        "first_kernel_calls_s": first_call_s,
    }
    step = results["jsbsim_c172p_step_us"]
    for key in ("sensor_measure_us", "ukf_frame_us", "aukf_frame_us",
                "aukf_reference_frame_us"):
        results[key.replace("_us", "_per_jsbsim_step")] = results[key] / step
    if args.json:
        print(json.dumps(results))
    else:
        for key, value in results.items():
            print(f"{key:40s} {value:10.3f}")


if __name__ == "__main__":
    main()
