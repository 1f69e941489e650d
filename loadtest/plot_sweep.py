#!/usr/bin/env python3
"""Latency against concurrent sessions from `capsule-loadtest --json` sweeps (issue 18 item 5).

    python3 -m venv /tmp/plot-venv && /tmp/plot-venv/bin/pip install matplotlib
    target/release/capsule-loadtest --in-process --models models --sessions 1,2,3,4,6 \\
        --seconds 10 --warmup 2 --clip-seconds 3 --full-sweep --json /tmp/ekf-vo.json
    target/release/capsule-loadtest ... --model-version fusion-20261217-60ed713d --json /tmp/network.json
    /tmp/plot-venv/bin/python loadtest/plot_sweep.py docs/loadtest-latency-vs-sessions.png \\
        ekf-vo=/tmp/ekf-vo.json network=/tmp/network.json

One line per sweep for the p99 from each frame's schedule (the latency a 30 fps client sees,
queueing included) and a dashed one for the p50 end to end, log scale, with the 100 ms limit of
a sustained step.
"""

import json
import sys

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402


def main():
    if len(sys.argv) < 3:
        sys.exit(__doc__)
    out = sys.argv[1]
    fig, ax = plt.subplots(figsize=(7.5, 4.5), dpi=120)
    for spec in sys.argv[2:]:
        label, path = spec.split("=", 1)
        with open(path) as f:
            steps = json.load(f)
        x = [s["sessions"] for s in steps]
        p99 = [s["p99_from_schedule_ms"] for s in steps]
        p50 = [s["p50_ms"] for s in steps]
        (line,) = ax.plot(x, p99, marker="o", label=f"{label}: p99 from schedule")
        ax.plot(x, p50, marker=".", linestyle="--", color=line.get_color(), label=f"{label}: p50")
    ax.axhline(100.0, color="grey", linewidth=0.8)
    ax.text(1.0, 110.0, "sustained limit (p99 from schedule 100 ms)", color="grey", fontsize=8)
    ax.set_yscale("log")
    ax.set_xlabel("concurrent 30 fps sessions")
    ax.set_ylabel("latency (ms)")
    ax.set_title("capsule-loadtest --in-process, 2 cores")
    ax.grid(True, which="both", linewidth=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out)
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
