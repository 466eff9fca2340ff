"""Deployment peers of `memseg bench --vs onnxruntime,openvino`: ONNX Runtime or OpenVINO running
the ONNX file memseg exports for the network it times (`memseg export onnx --mask`: fp32, batch
1, a fixed size, the uint8 mask as output), on THREADS threads (default 2), CPU only.

  <venv>/bin/pip install onnxruntime openvino
  <venv>/bin/python tools/reference/bench_onnx.py onnxruntime model.onnx 688x512 2 7

prints one JSON line (median and p90 of 7 timed runs after 2 untimed). With --serve the session
stays loaded and the script answers requests on stdin (serve.py's protocol; the last line is
{"peak_rss_mb": ...}), so that `memseg bench` can alternate its own forwards with the peer's.

Settings: ONNX Runtime with every graph optimisation, sequential execution, THREADS intra-op
threads and one inter-op thread; OpenVINO's CPU plugin with the latency hint, one stream,
THREADS inference threads and f32 inference precision (its default is bf16 on CPUs that have
it, which would not be the fp32 comparison).
"""
import json
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(__file__))
from serve import peak_rss_mb, serve as serve_requests  # noqa: E402


def load(engine, path, size, threads):
    h, w = (int(v) for v in size.split("x"))
    x = np.random.default_rng(0).standard_normal((1, 3, h, w), dtype=np.float32)
    if engine == "onnxruntime":
        import onnxruntime as ort

        options = ort.SessionOptions()
        options.intra_op_num_threads = threads
        options.inter_op_num_threads = 1
        options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        session = ort.InferenceSession(path, options, providers=["CPUExecutionProvider"])
        name = session.get_inputs()[0].name
        return (lambda: session.run(None, {name: x})), f"onnxruntime {ort.__version__}"
    if engine == "openvino":
        import openvino as ov

        config = {
            "PERFORMANCE_HINT": "LATENCY",
            "NUM_STREAMS": "1",
            "INFERENCE_NUM_THREADS": str(threads),
            "INFERENCE_PRECISION_HINT": "f32",
        }
        compiled = ov.Core().compile_model(path, "CPU", config)
        request = compiled.create_infer_request()
        name = compiled.inputs[0].get_any_name()
        return (lambda: request.infer({name: x})), f"openvino {ov.get_version()} f32"
    raise SystemExit(f"{engine}: expected onnxruntime or openvino")


def timed(run, n):
    times = []
    for _ in range(n):
        t = time.perf_counter()
        run()
        times.append(1e3 * (time.perf_counter() - t))
    return times


def main(engine, path, size, warmup, iters):
    threads = int(os.environ.get("THREADS", "2"))
    run, framework = load(engine, path, size, threads)
    timed(run, warmup)
    times = sorted(timed(run, iters))
    p90 = times[min(len(times), -(-len(times) * 9 // 10)) - 1]
    print(json.dumps(dict(file=path, framework=framework, threads=threads, median_ms=times[len(times) // 2],
                          p90_ms=p90, peak_rss_mb=peak_rss_mb())))


def serve(engine, path, size, warmup):
    threads = int(os.environ.get("THREADS", "2"))
    run, framework = load(engine, path, size, threads)
    timed(run, warmup)
    serve_requests(lambda n: timed(run, n), dict(framework=framework, threads=threads),
                   lambda: dict(peak_rss_mb=peak_rss_mb()))


if __name__ == "__main__":
    args = sys.argv[1:]
    if "--serve" in args:
        args.remove("--serve")
        engine, path, size, warmup = args[:4]
        serve(engine, path, size, int(warmup))
    else:
        engine, path, size, warmup, iters = args[:5]
        main(engine, path, size, int(warmup), int(iters))
