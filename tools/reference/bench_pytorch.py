"""PyTorch side of `memseg bench`: the same networks (networks_golden.py definitions, fp32, eval,
batch 1), the same timing protocol (warm-up, then the median and p90 of timed forwards).

Run beside memseg in the same window (`memseg bench --vs-pytorch` does it); the mode is nchw
(default), channels_last, or bf16 (autocast, channels_last):
  <venv>/bin/python tools/reference/bench_pytorch.py resnet18-os16-deeplabv3 688x512 2 7 nchw

With --serve the model stays loaded and the script answers requests on stdin (serve.py's
protocol; the last line is {"peak_rss_mb": ...}), so that `memseg bench` can interleave its own
forwards with PyTorch's (the machine's speed drifts over minutes; timing both sides in
alternating rounds compares them in the same conditions).
"""
import json
import os
import sys
import time

import torch

sys.path.insert(0, os.path.dirname(__file__))
from networks_golden import build  # noqa: E402
from serve import peak_rss_mb, serve as serve_requests  # noqa: E402


def load(name, size, mode):
    torch.set_default_dtype(torch.float32)
    torch.set_num_threads(int(os.environ.get("THREADS", "2")))
    h, w = (int(v) for v in size.split("x"))
    model = build(name, 24).float().eval()
    x = torch.randn(1, 3, h, w)
    if mode in ("channels_last", "bf16"):
        model = model.to(memory_format=torch.channels_last)
        x = x.to(memory_format=torch.channels_last)
    return model, x


def timed(model, x, mode, n):
    times = []
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16, enabled=mode == "bf16"):
        for _ in range(n):
            t = time.perf_counter()
            model(x)
            times.append(1e3 * (time.perf_counter() - t))
    return times


def main(name, size, warmup, iters, mode="nchw"):
    model, x = load(name, size, mode)
    timed(model, x, mode, warmup)
    times = sorted(timed(model, x, mode, iters))
    p90 = times[min(len(times), -(-len(times) * 9 // 10)) - 1]
    print(json.dumps(dict(model=name, framework=f"pytorch {torch.__version__} {mode}", threads=torch.get_num_threads(),
                          median_ms=times[len(times) // 2], p90_ms=p90, peak_rss_mb=peak_rss_mb())))


def serve(name, size, warmup, mode):
    model, x = load(name, size, mode)
    timed(model, x, mode, warmup)
    serve_requests(lambda n: timed(model, x, mode, n),
                   dict(framework=f"pytorch {torch.__version__} {mode}", threads=torch.get_num_threads()),
                   lambda: dict(peak_rss_mb=peak_rss_mb()))


if __name__ == "__main__":
    args = [a for a in sys.argv[1:] if a != "--serve"]
    if "--serve" in sys.argv[1:]:
        serve(args[0], args[1], int(args[2]), args[4] if len(args) > 4 else "nchw")
    else:
        main(args[0], args[1], int(args[2]), int(args[3]), *(args[4:5] or ["nchw"]))
