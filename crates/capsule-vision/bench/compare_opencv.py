#!/usr/bin/env python3
"""Side-by-side timings for BENCHMARKS.md: OpenCV's Farneback (one thread) and scikit-image's
Frangi on the same 640x480 inputs as `cargo run --release -p capsule-vision --example vision_bench`
(Middlebury RubberWhale frame10/frame11 resized bilinearly to 640x480).

    python3 -m venv /tmp/vision-venv
    /tmp/vision-venv/bin/pip install opencv-python-headless scikit-image
    cargo build --release -p capsule-vision --example vision_bench
    /tmp/vision-venv/bin/python crates/capsule-vision/bench/compare_opencv.py [RUNS] [RUST_BENCH]

RUST_BENCH (default: target/release/examples/vision_bench under $CARGO_TARGET_DIR or the workspace)
is run right after the Python timings, and again before them, so that both sides are measured
in the same run on a machine whose load may vary.
"""

import os
import subprocess
import sys
import time

import cv2
import numpy as np
import skimage
from skimage.filters import frangi

HERE = os.path.dirname(os.path.abspath(__file__))
DATA = os.path.join(HERE, "..", "..", "..", "tests", "data", "middlebury", "RubberWhale")


def load(name):
    img = cv2.imread(os.path.join(DATA, name), cv2.IMREAD_GRAYSCALE)
    return cv2.resize(img, (640, 480), interpolation=cv2.INTER_LINEAR)


def timed(runs, fn):
    fn()  # warm-up
    ms = []
    for _ in range(runs):
        t = time.perf_counter()
        fn()
        ms.append((time.perf_counter() - t) * 1e3)
    ms.sort()
    pick = lambda p: ms[int(round((len(ms) - 1) * p))]
    return pick(0.5), pick(0.99), ms[0]


def rust_bench(path, runs):
    if path and os.path.exists(path):
        print(f"--- {path} {runs}")
        sys.stdout.flush()
        subprocess.run([path, str(runs)], check=True)
    else:
        print(f"--- Rust bench binary not found at {path!r}: build it first")


def main():
    runs = int(sys.argv[1]) if len(sys.argv) > 1 else 20
    target = os.environ.get("CARGO_TARGET_DIR", os.path.join(HERE, "..", "..", "..", "target"))
    rust = sys.argv[2] if len(sys.argv) > 2 else os.path.join(target, "release", "examples", "vision_bench")
    rust_bench(rust, runs)
    print("---")
    cv2.setNumThreads(1)
    a, b = load("frame10.png"), load("frame11.png")
    print(f"OpenCV {cv2.__version__}, scikit-image {skimage.__version__}, 640x480, "
          f"{runs} runs, cv2.setNumThreads(1) (median / p99 / min, ms)")
    sets = {
        "farneback class defaults (levels 5, win 13, it 10)": (0.5, 5, 13, 10, 5, 1.1, 0),
        "farneback tutorial (levels 3, win 15, it 3)": (0.5, 3, 15, 3, 5, 1.2, 0),
    }
    for label, p in sets.items():
        r = timed(runs, lambda: cv2.calcOpticalFlowFarneback(a, b, None, *p))
        print(f"{label:58} {r[0]:8.2f} {r[1]:8.2f} {r[2]:8.2f}")
    x = a.astype(np.float64) / 255.0
    fr = max(3, runs // 4)
    r = timed(fr, lambda: frangi(x, sigmas=[1, 2, 3, 4], alpha=0.5, beta=0.5, gamma=None,
                                 black_ridges=True, mode="reflect"))
    print(f"{'skimage frangi sigmas 1-4 (reflect, gamma None), ' + str(fr) + ' runs':58} "
          f"{r[0]:8.2f} {r[1]:8.2f} {r[2]:8.2f}")
    rust_bench(rust, runs)


if __name__ == "__main__":
    main()
