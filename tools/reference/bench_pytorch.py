"""PyTorch side of `memseg bench`: the same networks (networks_golden.py definitions, fp32, eval,
batch 1), the same timing protocol (warm-up, then the median and p90 of timed forwards).

Run beside memseg in the same window (`memseg bench --vs-pytorch` does it); the last argument
is the mode: nchw (default), channels_last, or bf16 (autocast, channels_last):
  /work/venv/bin/python tools/reference/bench_pytorch.py resnet18-os16-deeplabv3 688x512 2 7 nchw
"""
import json
import os
import resource
import sys
import time

import torch

sys.path.insert(0, os.path.dirname(__file__))
from networks_golden import build  # noqa: E402


def main(name, size, warmup, iters, mode="nchw"):
    torch.set_default_dtype(torch.float32)
    torch.set_num_threads(int(os.environ.get("THREADS", "2")))
    h, w = (int(v) for v in size.split("x"))
    model = build(name, 24).float().eval()
    x = torch.randn(1, 3, h, w)
    if mode in ("channels_last", "bf16"):
        model = model.to(memory_format=torch.channels_last)
        x = x.to(memory_format=torch.channels_last)
    times = []
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16, enabled=mode == "bf16"):
        for i in range(warmup + iters):
            t = time.perf_counter()
            model(x)
            if i >= warmup:
                times.append(time.perf_counter() - t)
    times.sort()
    p90 = times[min(len(times), -(-len(times) * 9 // 10)) - 1]
    print(json.dumps(dict(model=name, framework=f"pytorch {torch.__version__} {mode}", threads=torch.get_num_threads(),
                          median_ms=1e3 * times[len(times) // 2], p90_ms=1e3 * p90,
                          peak_rss_mb=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e3)))


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2], int(sys.argv[3]), int(sys.argv[4]), *(sys.argv[5:6] or ["nchw"]))
