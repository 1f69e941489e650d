#!/usr/bin/env python3
"""Runs a bundle's graphs in onnxruntime on the inputs recorded by the `dump_io` example and
compares the outputs with tract's (and with the f64 reference forward, when recorded).

    cargo run --release -p capsule-model --example dump_io -- /tmp/capsule-dump
    python3 -m venv /tmp/ortvenv && /tmp/ortvenv/bin/pip install onnxruntime numpy
    /tmp/ortvenv/bin/python crates/capsule-model/check/onnxruntime_check.py /tmp/capsule-dump

Exit status 0 if every output agrees with tract within --tolerance (default 1e-5), else 1.
"""
import argparse
import json
import os
import sys

import numpy as np
import onnxruntime as ort


def array(entry):
    return np.asarray(entry["data"], dtype=np.float64).reshape(entry["shape"])


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("dump_dir", help="directory written by the dump_io example")
    parser.add_argument("--tolerance", type=float, default=1e-5)
    args = parser.parse_args()

    with open(os.path.join(args.dump_dir, "io.json")) as f:
        dump = json.load(f)
    ok = True
    summary = []
    for bundle in dump["bundles"]:
        sessions = {}
        worst = {}
        for case in bundle["cases"]:
            graph = case["graph"]
            path = os.path.join(bundle["dir"], graph)
            if path not in sessions:
                opts = ort.SessionOptions()
                opts.intra_op_num_threads = 1
                sessions[path] = ort.InferenceSession(path, opts, providers=["CPUExecutionProvider"])
            sess = sessions[path]
            feeds = {name: array(v).astype(np.float32) for name, v in case["inputs"].items()}
            names = [o.name for o in sess.get_outputs()]
            results = dict(zip(names, sess.run(names, feeds)))
            for kind in ("tract", "reference"):
                expected = case.get(kind)
                if not expected:
                    continue
                for name, v in expected.items():
                    diff = float(np.max(np.abs(results[name].astype(np.float64) - array(v))))
                    key = (graph, kind)
                    worst[key] = max(worst.get(key, 0.0), diff)
        for (graph, kind), diff in sorted(worst.items()):
            line = f"{bundle['version']} {graph}: onnxruntime vs {kind}: max abs diff {diff:.3e}"
            if kind == "tract" and not diff <= args.tolerance:
                ok = False
                line += f"  > tolerance {args.tolerance:g}"
            summary.append(line)
            print(line)
    print(f"onnxruntime {ort.__version__}, numpy {np.__version__}; {'OK' if ok else 'FAILED'}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
