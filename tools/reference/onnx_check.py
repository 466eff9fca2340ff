"""Checks `memseg export onnx` files with the reference tools: onnx.checker (full_check, with
shape inference) and onnxruntime, against what memseg itself computed for the sample input
written beside each file (`--write-sample`). By default every registry entry is exported with
fresh weights at a fixed size, with symbolic sizes where the network allows them, and as a
uint8 mask with normalisation inside the graph.

Run (docs/deployment.md records the output):
  cargo build --release -p memseg-cli
  <venv>/bin/pip install onnx onnxruntime
  <venv>/bin/python tools/reference/onnx_check.py [--memseg target/release/memseg] [NAME ...]
"""
import argparse
import os
import subprocess
import sys
import tempfile

import numpy as np
import onnx
import onnxruntime as ort

TOL = 1e-4


def registry(memseg):
    out = subprocess.run([memseg, "stats"], check=True, capture_output=True, text=True).stdout
    names = [line.split()[0] for line in out.splitlines() if line.strip() and "-os" in line.split()[0]]
    return [n for base in names for n in (base, base + "-mem")]


def export(memseg, name, path, extra):
    cmd = [memseg, "export", "onnx", "--model", name, "--out", path, "--write-sample", *extra]
    subprocess.run(cmd, check=True, capture_output=True, text=True)


def check(path):
    model = onnx.load(path)
    onnx.checker.check_model(model, full_check=True)
    x = np.load(path + ".sample-input.npy")
    want = np.load(path + ".sample-output.npy")
    opts = ort.SessionOptions()
    opts.log_severity_level = 3
    sess = ort.InferenceSession(path, opts, providers=["CPUExecutionProvider"])
    got = sess.run(None, {"image": x})[0]
    assert got.shape == want.shape, (got.shape, want.shape)
    if want.dtype == np.uint8:
        return "mask agreement %.5f" % float(np.mean(got == want)), float(np.mean(got == want)) >= 0.999
    rel = float(np.linalg.norm(got.astype(np.float64) - want) / np.linalg.norm(want.astype(np.float64)))
    return "relative %.2e, max abs %.2e" % (rel, float(np.max(np.abs(got - want)))), rel <= TOL


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--memseg", default="target/release/memseg")
    ap.add_argument("names", nargs="*")
    a = ap.parse_args()
    names = a.names or registry(a.memseg)
    print(f"onnx {onnx.__version__}, onnxruntime {ort.__version__}")
    failures = 0
    with tempfile.TemporaryDirectory() as tmp:
        for name in names:
            variants = [("fixed 33x45", ["--size", "33x45"])]
            if "pspnet" not in name:
                variants.append(("symbolic", []))
            variants.append(("mask+raw 33x45", ["--size", "33x45", "--mask", "--raw-rgb"]))
            for label, extra in variants:
                path = os.path.join(tmp, "m.onnx")
                export(a.memseg, name, path, extra)
                try:
                    what, ok = check(path)
                except Exception as e:  # report and go on: one line per failure
                    what, ok = f"error: {e}", False
                failures += not ok
                print(f"{'ok  ' if ok else 'FAIL'} {name:36s} {label:15s} {what}")
    print(f"{failures} failures")
    sys.exit(1 if failures else 0)


if __name__ == "__main__":
    main()
