"""Per-frame cost of the MCAP run log, by compression and chunk size, against mcap's writer.

Usage: python tools/bench_log.py [--frames N] [--repeats R]
"""

from __future__ import annotations

import argparse

from autopilot.bench import BENCH_TOPICS, measure_frame_cost
from autopilot.log.writer import DEFAULT_CHUNK_SIZE_BYTES, Compression


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=6000)
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    sizes = {topic: len(fields) for topic, fields in BENCH_TOPICS.items()}
    print(f"topics {sizes} doubles; {args.frames} frames; min of {args.repeats} repeats")
    print(f"{'compression':>11} {'chunk KiB':>9} {'us/frame':>9} {'mcap us/frame':>13} "
          f"{'ratio':>6} {'B/frame':>8} {'frames/chunk':>12} {'s/chunk @120Hz':>14}")
    for chunk_size in (DEFAULT_CHUNK_SIZE_BYTES // 2, DEFAULT_CHUNK_SIZE_BYTES,
                       DEFAULT_CHUNK_SIZE_BYTES * 2):
        for compression in Compression:
            cost = measure_frame_cost(frames=args.frames, repeats=args.repeats,
                                      compression=compression, chunk_size_bytes=chunk_size)
            print(f"{compression.name:>11} {chunk_size // 1024:>9} {cost.us_per_frame:>9.2f} "
                  f"{cost.mcap_writer_us_per_frame:>13.2f} "
                  f"{cost.mcap_writer_us_per_frame / cost.us_per_frame:>6.1f} "
                  f"{cost.bytes_per_frame:>8.0f} {cost.frames_per_chunk:>12.0f} "
                  f"{cost.frames_per_chunk / 120:>14.2f}")
    frame_only = {"/frame": BENCH_TOPICS["/frame"]}
    cost = measure_frame_cost(topics=frame_only, frames=args.frames, repeats=args.repeats)
    print(f"/frame alone (25 doubles, defaults): {cost.us_per_frame:.2f} us/frame, "
          f"mcap writer {cost.mcap_writer_us_per_frame:.2f}; "
          f"{cost.frames_per_chunk:.0f} frames a chunk ({cost.frames_per_chunk / 120:.2f} s)")


if __name__ == "__main__":
    main()
