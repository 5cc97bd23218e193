"""Issue 9's calm-air goal over a campaign's logs: the largest bank and the largest heading
error from the held heading, over every run (figures, not a test).

    python tools/lateral_check.py DIR        # DIR: an `autopilot campaign --out` folder
"""

from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from autopilot.log.reader import read_run_log  # noqa: E402
from autopilot.replay import frame_columns  # noqa: E402


def main(folder: str) -> int:
    worst_h = worst_phi = 0.0
    n = 0
    for f in sorted(Path(folder).glob("runs/*.mcap")):
        log = read_run_log(f)
        c = frame_columns(log)
        held = (log.attachments.get("lateral.json") or {}).get("heading_rad", c["psi_rad"][0])
        err = np.degrees(np.abs(np.remainder(c["psi_rad"] - held + math.pi, 2 * math.pi) - math.pi))
        worst_h = max(worst_h, float(err.max()))
        worst_phi = max(worst_phi, float(np.degrees(np.abs(c["phi_rad"])).max()))
        n += 1
    print(f"{n} runs: largest bank {worst_phi:.2f} deg, largest heading error {worst_h:.2f} deg")
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1]))
