"""PyTorch side of `memseg bench`: the same networks (networks_golden.py definitions, fp32, eval,
batch 1), the same timing protocol (warm-up, then the median and p90 of timed forwards).

Run beside memseg in the same window:
  /work/venv/bin/python tools/reference/bench_pytorch.py resnet18-os16-deeplabv3 688x512 2 7
"""
import json
import os
import resource
import sys
import time

import torch

sys.path.insert(0, os.path.dirname(__file__))
from networks_golden import build  # noqa: E402


def main(name, size, warmup, iters):
    torch.set_default_dtype(torch.float32)
    torch.set_num_threads(int(os.environ.get("THREADS", "2")))
    h, w = (int(v) for v in size.split("x"))
    model = build(name, 24).float().eval()
    x = torch.randn(1, 3, h, w)
    times = []
    with torch.no_grad():
        for i in range(warmup + iters):
            t = time.perf_counter()
            model(x)
            if i >= warmup:
                times.append(time.perf_counter() - t)
    times.sort()
    p90 = times[min(len(times), -(-len(times) * 9 // 10)) - 1]
    print(json.dumps(dict(model=name, framework=f"pytorch {torch.__version__} fp32", threads=torch.get_num_threads(),
                          median_ms=1e3 * times[len(times) // 2], p90_ms=1e3 * p90,
                          peak_rss_mb=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e3)))


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2], int(sys.argv[3]), int(sys.argv[4]))
