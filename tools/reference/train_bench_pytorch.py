"""PyTorch side of `memseg bench-train`: training steps of the same networks (networks_golden.py
definitions, memory as the official code's model/memory.py, memory_golden.official), the same
recipe (CE with ignore 255 + 0.4 aux CE + 0.05 triplet, SGD momentum 0.9, weight decay 1e-4),
the same timing protocol (warm-up steps, then the median and p90 of timed steps). Prints one
JSON line: step times, images per second, peak memory (CUDA: max allocated; CPU: peak RSS).

  /work/venv/bin/python tools/reference/train_bench_pytorch.py resnet18-os16-deeplabv3 8 512x512 2 5 cpu mem
  python tools/reference/train_bench_pytorch.py mobilenetv2-os16-upsampling 8 512x512 3 10 cuda nomem
"""
import json
import os
import resource
import sys
import time

import torch
import torch.nn.functional as F

sys.path.insert(0, os.path.dirname(__file__))
from memory_golden import official  # noqa: E402
from networks_golden import build  # noqa: E402

CLASSES = 24


def main(name, batch, size, warmup, iters, device, memory):
    torch.set_default_dtype(torch.float32)  # networks_golden sets float64 for its fixtures
    torch.set_num_threads(int(os.environ.get("THREADS", str(os.cpu_count()))))
    h, w = (int(v) for v in size.split("x"))
    dev = torch.device("cuda" if device.startswith("cuda") else "cpu")
    model = build(name, CLASSES).float().to(dev).train()
    gen = torch.Generator().manual_seed(0)
    x = torch.randn(batch, 3, h, w, generator=gen).to(dev)
    y = torch.randint(0, CLASSES, (batch, h, w), generator=gen).to(dev)
    y[:, ::7, ::5] = 255
    items = None  # K x D, made at the first step once D is known
    gamma = torch.tensor(0.1, device=dev)
    opt = torch.optim.SGD(model.parameters(), lr=0.01, momentum=0.9, weight_decay=1e-4)
    times = []
    if dev.type == "cuda":
        torch.cuda.reset_peak_memory_stats()
    for i in range(warmup + iters):
        if dev.type == "cuda":
            torch.cuda.synchronize()
        t = time.perf_counter()
        aux_in, f = model.encoder(x)
        loss = 0.0
        if memory:
            if items is None:
                items = F.normalize(torch.rand(CLASSES, f.shape[1], generator=gen), dim=1).to(dev)
            f, triplet, _, items = official(f, items, gamma)
            loss = 0.05 * triplet
        logits = F.interpolate(model.decoder(f), size=(h, w), mode="bilinear", align_corners=True)
        loss = loss + F.cross_entropy(logits, y, ignore_index=255)
        if model.aux is not None:
            aux = F.interpolate(model.aux(aux_in), size=(h, w), mode="bilinear", align_corners=True)
            loss = loss + 0.4 * F.cross_entropy(aux, y, ignore_index=255)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        float(loss.detach())  # wait for the step
        if dev.type == "cuda":
            torch.cuda.synchronize()
        if i >= warmup:
            times.append(time.perf_counter() - t)
    times.sort()
    p90 = times[min(len(times), -(-len(times) * 9 // 10)) - 1]
    median = times[len(times) // 2]
    peak = torch.cuda.max_memory_allocated() / 1e6 if dev.type == "cuda" else resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e3
    print(json.dumps(dict(model=name + ("-mem" if memory else ""), framework=f"pytorch {torch.__version__}",
                          device=torch.cuda.get_device_name() if dev.type == "cuda" else f"cpu x{torch.get_num_threads()}",
                          batch=batch, median_ms=1e3 * median, p90_ms=1e3 * p90, images_per_s=batch / median,
                          peak_mb=peak, peak_kind="cuda max allocated" if dev.type == "cuda" else "peak RSS")))


if __name__ == "__main__":
    a = sys.argv[1:]
    main(a[0], int(a[1]), a[2], int(a[3]), int(a[4]), a[5], a[6] == "mem")
