"""`autopilot bench`: raw JSBSim stepping against the closed loop, in one process, as ratios.

The machine is shared and noisy, so each figure is the best of a few repeats and the
figure that matters is the ratio closed/raw measured in the same run.
"""

from __future__ import annotations

import time
from pathlib import Path

from autopilot.plant.linearise import linearise
from autopilot.plant.session import JSBSimSession
from autopilot.plant.trim import trim
from autopilot.profile import load_profile

__all__ = ["run_bench", "raw_steps_per_s", "trim_linearise_s", "closed_loop_steps_per_s"]


def raw_steps_per_s(seconds: float, *, aircraft: str = "c172p") -> float:
    with JSBSimSession(load_profile(aircraft)) as s:
        trim(s, altitude_ft=5000.0, airspeed_kts=100.0)
        run = s.fdm.run
        n = int(seconds * s.rate_hz)
        t0 = time.perf_counter()
        for _ in range(n):
            run()
        return n / (time.perf_counter() - t0)


def trim_linearise_s(*, aircraft: str = "c172p") -> float:
    t0 = time.perf_counter()
    with JSBSimSession(load_profile(aircraft)) as s:
        t = trim(s, altitude_ft=5000.0, airspeed_kts=100.0)
        linearise(s, t)
    return time.perf_counter() - t0


def closed_loop_steps_per_s(seconds: float, *, controller: str = "fpid-lqr", estimator: str = "none",
                            log: bool = True, tmpdir: str | None = None) -> float:
    """Steps per second of the frame loop alone (trim and linearisation excluded)."""
    import tempfile
    from pathlib import Path

    from autopilot import loop
    from autopilot.scenario import scenario_from_dict

    doc = {"scenario": {"name": "bench", "controller": controller, "estimator": estimator,
                        "duration_s": seconds, "seed": 1},
           "trim": {"altitude_ft": 5000.0, "airspeed_kts": 100.0},
           "reference": [{"signal": "h_ft", "kind": "step", "t_s": 1.0, "change": 100.0}]}
    if estimator != "none":
        doc.update(_paper_noise())
    s = scenario_from_dict(doc, source="<bench>")
    profile, t0, model, lateral, session = loop.prepare(s)
    with tempfile.TemporaryDirectory() as d:
        try:
            start = time.perf_counter()
            r = loop._fly(s, profile, t0, model, session, log_path=Path(d) / "bench.mcap", log=log, wall0=start,
                          lateral=lateral)
            elapsed = time.perf_counter() - start
        finally:
            session.close()
    return r.frames / elapsed


def _paper_noise() -> dict:
    """The sensors and AUKF tuning of the paper's noise experiment (scenarios/paper/noise_aukf.toml)."""
    from autopilot.scenario import load_scenario

    s = load_scenario(Path(__file__).resolve().parent.parent / "scenarios" / "paper" / "noise_aukf.toml")
    return {"sensors": {"noise_std": dict(s.noise_std)}, "estimator": dict(s.estimator_options)}


def run_bench(*, seconds: float = 30.0, repeats: int = 3) -> int:
    raw = max(raw_steps_per_s(seconds) for _ in range(repeats))
    tl = min(trim_linearise_s() for _ in range(repeats))
    print(f"trim + linearise c172p, 5000 ft 100 KCAS: {tl * 1e3:.1f} ms (goal < 200 ms)")
    print(f"raw JSBSim c172p at 120 Hz:              {raw:10.0f} steps/s ({1e6 / raw:.2f} us/step)")
    closed_nolog = max(closed_loop_steps_per_s(seconds, log=False) for _ in range(repeats))
    print(f"closed loop fpid-lqr, no logging:        {closed_nolog:10.0f} steps/s "
          f"(ratio {closed_nolog / raw:.3f})")
    closed = max(closed_loop_steps_per_s(seconds, log=True) for _ in range(repeats))
    print(f"closed loop fpid-lqr, MCAP logging on:   {closed:10.0f} steps/s (ratio {closed / raw:.3f})")
    per_frame_log_us = 1e6 / closed - 1e6 / closed_nolog
    print(f"logging cost per frame:                  {per_frame_log_us:10.2f} us")
    aukf_us = aukf_frame_us()
    print(f"one AUKF frame (predict, update, adapt): {aukf_us:10.2f} us "
          f"({aukf_us * raw / 1e6:.2f} raw steps; goal <= 2)")
    closed_aukf = max(closed_loop_steps_per_s(seconds, estimator="aukf", log=True) for _ in range(repeats))
    print(f"closed loop fpid-lqr + sensors + AUKF, logging on: {closed_aukf:10.0f} steps/s "
          f"(ratio {closed_aukf / raw:.3f})")
    print(f"closed/raw ratio (fpid-lqr, logging on): {closed / raw:.3f}")
    return 0


def aukf_frame_us() -> float:
    """Microseconds of one AUKF frame on the c172p design-point model."""

    from autopilot.estimation.ukf import benchmark_frame_us
    from autopilot.loop import build_estimation
    from autopilot.scenario import scenario_from_dict

    doc = {"scenario": {"name": "bench", "estimator": "aukf", "duration_s": 1.0},
           "trim": {"altitude_ft": 5000.0, "airspeed_kts": 100.0}, **_paper_noise()}
    s = scenario_from_dict(doc, source="<bench>")
    with JSBSimSession(load_profile("c172p")) as sess:
        t = trim(sess, altitude_ft=5000.0, airspeed_kts=100.0)
        model = linearise(sess, t)
    _, est = build_estimation(s, model, 1 / 120)
    return benchmark_frame_us(est)
