#!/usr/bin/env python3
"""OpenCV's anchor for the image part of a frame (issue 18): `imdecode` with
IMREAD_REDUCED_GRAYSCALE_4 (DCT-domain reduced decoding straight to 160x120 grey) plus
`calcOpticalFlowFarneback` (class defaults, one thread) from the reference keyframe at that size,
with the same keyframe rule as the pipeline (mean flow magnitude, in full-resolution pixels,
>= tau makes the frame the new reference). Also times OpenCV's full-size grey decode, which is
what the classical VO needs.

    python3 -m venv /tmp/vision-venv && /tmp/vision-venv/bin/pip install opencv-python-headless
    cargo build --release -p capsule-preprocess-service --example frame_cost
    target/release/examples/frame_cost --frames 300 --passes 1 --dump /tmp/frames
    /tmp/vision-venv/bin/python services/preprocess/bench/opencv_anchor.py /tmp/frames [TAU_PX]

Prints the mean per frame, ms, beside which the frame_cost figures of the same frames go.
"""

import glob
import os
import sys
import time

import cv2
import numpy as np


def main():
    folder = sys.argv[1]
    tau = float(sys.argv[2]) if len(sys.argv) > 2 else 8.0
    cv2.setNumThreads(1)
    blobs = [np.fromfile(p, dtype=np.uint8) for p in sorted(glob.glob(os.path.join(folder, "*.jpg")))]
    if len(blobs) < 2:
        sys.exit(f"no frames in {folder}")
    reduced_decode, full_decode, flow_ms = [], [], []
    reference = None
    keyframes = 0
    for blob in blobs:
        t = time.perf_counter()
        full = cv2.imdecode(blob, cv2.IMREAD_GRAYSCALE)
        full_decode.append((time.perf_counter() - t) * 1e3)
        t = time.perf_counter()
        small = cv2.imdecode(blob, cv2.IMREAD_REDUCED_GRAYSCALE_4)
        reduced_decode.append((time.perf_counter() - t) * 1e3)
        scale = full.shape[1] / small.shape[1]
        if reference is None:
            reference = small
            continue
        t = time.perf_counter()
        flow = cv2.calcOpticalFlowFarneback(reference, small, None, 0.5, 5, 13, 10, 5, 1.1, 0)
        flow_ms.append((time.perf_counter() - t) * 1e3)
        if float(np.mean(np.hypot(flow[..., 0], flow[..., 1]))) * scale >= tau:
            reference = small
            keyframes += 1
    mean = lambda v: sum(v) / len(v)
    print(f"OpenCV {cv2.__version__}, {len(blobs)} frames {full.shape[1]}x{full.shape[0]}, one thread, tau {tau} px: "
          f"{keyframes} keyframes")
    print(f"  decode, reduced 4x to grey (IMREAD_REDUCED_GRAYSCALE_4)  mean {mean(reduced_decode):6.2f} ms")
    print(f"  decode, full size to grey (IMREAD_GRAYSCALE)             mean {mean(full_decode):6.2f} ms")
    print(f"  Farneback class defaults at {small.shape[1]}x{small.shape[0]} from the reference   mean {mean(flow_ms):6.2f} ms")
    print(f"  anchor (reduced decode + flow)                          mean {mean(reduced_decode) + mean(flow_ms):6.2f} ms")


if __name__ == "__main__":
    main()
