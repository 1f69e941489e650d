#!/usr/bin/env python3
"""capsule-vo's corners and pyramidal Lucas-Kanade against OpenCV's, side by side in one run.

    python3 -m venv /tmp/vo-venv && /tmp/vo-venv/bin/pip install opencv-python-headless numpy
    cargo build --release -p capsule-vo --example klt_points -j 1
    /tmp/vo-venv/bin/python crates/capsule-vo/bench/klt_vs_opencv.py [RUNS] [RUST_BINARY] [--round-levels]

For every Middlebury pair in tests/data/middlebury (first frame, second frame): the grey frames
(cv2.IMREAD_GRAYSCALE) are written as 8-bit PNGs that both sides read; OpenCV's
goodFeaturesToTrack(maxCorners 1000, quality 0.01, minDistance 7, blockSize 3) gives the
points; both trackers (winSize 21x21, maxLevel 3, 30 iterations / eps 0.01, minEigThreshold
1e-4; OpenCV on one thread) track them; reported: the end-point difference between the two
results over the points both track (median, p90, max), status agreement, the median of RUNS
timings of one call each (OpenCV: calcOpticalFlowPyrLK, which builds both pyramids; ours:
both pyramids + the forward track), and how many of OpenCV's corners ours reproduces exactly.
"""

import os
import subprocess
import sys
import tempfile
import time

import cv2
import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.join(HERE, "..", "..", "..")
DATA = os.path.join(ROOT, "tests", "data", "middlebury")
PAIRS = [
    ("RubberWhale", "frame10.png", "frame11.png"),
    ("Dimetrodon", "frame10.png", "frame11.png"),
    ("Venus", "frame10.png", "frame11.png"),
    ("mysine", "mysine9.png", "mysine10.png"),
    ("square", "square9.png", "square10.png"),
]
LK = dict(winSize=(21, 21), maxLevel=3, criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 0.01),
          minEigThreshold=1e-4)


def timed(runs, fn):
    fn()
    ms = []
    for _ in range(runs):
        t = time.perf_counter()
        fn()
        ms.append((time.perf_counter() - t) * 1e3)
    ms.sort()
    return ms[len(ms) // 2], ms[0]


def main():
    args = [a for a in sys.argv[1:] if not a.startswith("--")]
    flags = [a for a in sys.argv[1:] if a.startswith("--")]
    runs = int(args[0]) if args else 20
    target = os.environ.get("CARGO_TARGET_DIR", os.path.join(ROOT, "target"))
    rust = args[1] if len(args) > 1 else os.path.join(target, "release", "examples", "klt_points")
    cv2.setNumThreads(1)
    print(f"OpenCV {cv2.__version__}, threads {cv2.getNumThreads()}, runs {runs}, rust {rust} {' '.join(flags)}")
    all_diffs = []
    ratios = []
    tmp = tempfile.mkdtemp(prefix="klt-vs-opencv-")
    for name, a, b in PAIRS:
        prev = cv2.imread(os.path.join(DATA, name, a), cv2.IMREAD_GRAYSCALE)
        nxt = cv2.imread(os.path.join(DATA, name, b), cv2.IMREAD_GRAYSCALE)
        pa, pb, pts_file = (os.path.join(tmp, f"{name}_{s}") for s in ("a.png", "b.png", "pts.txt"))
        cv2.imwrite(pa, prev)
        cv2.imwrite(pb, nxt)
        corners = cv2.goodFeaturesToTrack(prev, maxCorners=1000, qualityLevel=0.01, minDistance=7, blockSize=3)
        pts = corners.reshape(-1, 2).astype(np.float32)
        np.savetxt(pts_file, pts, fmt="%.6f")
        p1, st, err = cv2.calcOpticalFlowPyrLK(prev, nxt, pts.reshape(-1, 1, 2), None, **LK)
        cv_ms, cv_min = timed(runs, lambda: cv2.calcOpticalFlowPyrLK(prev, nxt, pts.reshape(-1, 1, 2), None, **LK))
        out = subprocess.run([rust, pa, pb, pts_file, str(runs), "--corners", "1000", *flags], check=True,
                             capture_output=True, text=True).stdout
        ours = {}
        ours_corners = []
        times = {}
        kept = ""
        pose = ""
        for line in out.splitlines():
            f = line.split()
            if f[0] == "pt":
                ours[int(f[1])] = (float(f[2]), float(f[3]), f[4] == "1", float(f[5]))
            elif f[0] == "corner":
                ours_corners.append((int(float(f[1])), int(float(f[2]))))
            elif f[0] == "time_ms":
                times[f[1]] = (float(f[2]), float(f[3]))
            elif f[0] == "checked_kept":
                kept = " ".join(f[1:])
            elif f[0] == "pose_inliers":
                pose = " ".join(f[1:])
        p1 = p1.reshape(-1, 2)
        st = st.reshape(-1)
        err = err.reshape(-1)
        both = [i for i in range(len(pts)) if st[i] == 1 and ours[i][2]]
        diffs = np.array([np.hypot(p1[i, 0] - ours[i][0], p1[i, 1] - ours[i][1]) for i in both])
        agree = sum(1 for i in range(len(pts)) if (st[i] == 1) == ours[i][2])
        errd = np.array([abs(float(err[i]) - ours[i][3]) for i in both])
        all_diffs.extend(diffs.tolist())
        cv_set = {(int(round(x)), int(round(y))) for x, y in pts}
        same = len(cv_set & set(ours_corners))
        ratio = times["track"][0] / cv_ms
        ratio_reused = times["track_reused"][0] / cv_ms
        ratios.append(ratio)
        print(f"{name} {prev.shape[1]}x{prev.shape[0]}: {len(pts)} points, both tracked {len(both)}, "
              f"status agrees {agree}/{len(pts)}; end-point difference median {np.median(diffs):.4f} "
              f"p90 {np.percentile(diffs, 90):.4f} max {diffs.max():.4f} px; |err| difference median "
              f"{np.median(errd):.4f}; fb-checked kept {kept}; pose inliers (ours, guessed pinhole) {pose}")
        print(f"    time ms (median, min): ours {times['track'][0]:.3f} {times['track'][1]:.3f} "
              f"(pyramids rebuilt in place {times['track_reused'][0]:.3f} {times['track_reused'][1]:.3f}, one image pyramid (derivatives on first use) {times['pyramid'][0]:.3f}, with fb check {times['checked'][0]:.3f}), OpenCV "
              f"{cv_ms:.3f} {cv_min:.3f}: ratio {ratio:.2f}x, reused {ratio_reused:.2f}x")
        cv_c_ms, _ = timed(runs, lambda: cv2.goodFeaturesToTrack(prev, maxCorners=1000, qualityLevel=0.01,
                                                                  minDistance=7, blockSize=3))
        print(f"    corners: OpenCV {len(cv_set)}, ours {len(ours_corners)}, same pixel {same}; time ms ours "
              f"{times['corners'][0]:.3f}, OpenCV {cv_c_ms:.3f}")
    d = np.array(all_diffs)
    print(f"ALL: {len(d)} points, end-point difference median {np.median(d):.4f} p90 {np.percentile(d, 90):.4f} "
          f"px; time ratio per pair {', '.join(f'{r:.2f}' for r in ratios)}")


if __name__ == "__main__":
    main()
