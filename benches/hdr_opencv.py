#!/usr/bin/env python3
"""OpenCV MergeDebevec on the same 8-bit frames as `paintdome bench hdr`, for comparison.

Benchmark only (never used at runtime). Needs numpy and opencv-python-headless:
    pip install --user opencv-python-headless numpy

Input: a list file written by `paintdome bench hdr --opencv`, one (camera, flash) per line:
    CAMERA FLASH T0 PATH0 T1 PATH1 ...
with T the calibrated relative exposure of each loop. The response is recovered once with
CalibrateDebevec on the first group (not timed), then MergeDebevec merges every group with
it; frames are decoded before timing, as in the paintdome benchmark.
"""

import argparse
import sys
import time

import cv2
import numpy as np


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("list")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    cv2.setNumThreads(args.threads)
    groups = []
    with open(args.list) as f:
        for line in f:
            parts = line.split()
            if len(parts) < 4:
                continue
            pairs = list(zip(parts[2::2], parts[3::2]))
            times = np.array([float(t) for t, _ in pairs], dtype=np.float32)
            images = []
            for _, path in pairs:
                img = cv2.imread(path, cv2.IMREAD_COLOR)
                if img is None:
                    print(f"{path}: cannot read", file=sys.stderr)
                    return 1
                images.append(img)
            groups.append((images, times))
    if not groups:
        print("no groups in the list", file=sys.stderr)
        return 1
    response = cv2.createCalibrateDebevec().process(groups[0][0], groups[0][1])
    merge = cv2.createMergeDebevec()
    pixels = 0
    start = time.perf_counter()
    for _ in range(max(args.repeat, 1)):
        for images, times in groups:
            hdr = merge.process(images, times, response)
            pixels += hdr.shape[0] * hdr.shape[1]
    seconds = time.perf_counter() - start
    print(
        f"hdr bench (OpenCV {cv2.__version__} MergeDebevec): {len(groups)} groups x {args.repeat}, "
        f"{len(groups[0][0])} loops each, {args.threads} threads: {pixels / 1e6:.2f} MP in {seconds:.3f} s "
        f"= {pixels / 1e6 / seconds:.2f} MP/s"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
