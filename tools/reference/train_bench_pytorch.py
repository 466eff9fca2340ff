"""PyTorch side of `memseg bench-train`: training steps of the same networks (networks_golden.py
definitions, memory as the official code's model/memory.py, memory_golden.official), the same
recipe (CE with ignore 255 + 0.4 aux CE + 0.05 triplet, SGD momentum 0.9, weight decay 1e-4),
the same timing protocol (warm-up steps, then the median and p90 of timed steps). Prints one
JSON line: step times, images per second, peak memory (CUDA: max allocated; CPU: peak RSS).

  <venv>/bin/python tools/reference/train_bench_pytorch.py resnet18-os16-deeplabv3 8 512x512 2 5 cpu mem
  python tools/reference/train_bench_pytorch.py mobilenetv2-os16-upsampling 8 512x512 3 10 cuda nomem

With --serve the model and optimiser stay loaded and the script answers requests on stdin
(serve.py's protocol: "run N" times N steps; the last line is {"peak_mb": ..., "peak_kind":
...}), so that `memseg bench-train` can alternate its own steps with PyTorch's in rounds (the
machine's speed drifts over minutes; rounds in turn give both sides the same conditions).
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
from serve import serve as serve_requests  # noqa: E402

CLASSES = 24


class Trainer:
    """One network, its batch, optimiser and memory items, ready to run timed steps."""

    def __init__(self, name, batch, size, device, memory):
        torch.set_default_dtype(torch.float32)  # networks_golden sets float64 for its fixtures
        torch.set_num_threads(int(os.environ.get("THREADS", str(os.cpu_count()))))
        h, w = (int(v) for v in size.split("x"))
        self.size = (h, w)
        self.dev = torch.device("cuda" if device.startswith("cuda") else "cpu")
        self.memory = memory
        self.model = build(name, CLASSES).float().to(self.dev).train()
        self.gen = torch.Generator().manual_seed(0)
        self.x = torch.randn(batch, 3, h, w, generator=self.gen).to(self.dev)
        y = torch.randint(0, CLASSES, (batch, h, w), generator=self.gen)
        y[:, ::7, ::5] = 255
        self.y = y.to(self.dev)
        self.items = None  # K x D, made at the first step once D is known
        self.gamma = torch.tensor(0.1, device=self.dev)
        self.opt = torch.optim.SGD(self.model.parameters(), lr=0.01, momentum=0.9, weight_decay=1e-4)
        if self.dev.type == "cuda":
            torch.cuda.reset_peak_memory_stats()
        self.row = dict(model=name + ("-mem" if memory else ""), framework=f"pytorch {torch.__version__}",
                        device=torch.cuda.get_device_name() if self.dev.type == "cuda" else f"cpu x{torch.get_num_threads()}",
                        batch=batch)

    def step(self):
        """One training step; its time in seconds."""
        model, (h, w) = self.model, self.size
        if self.dev.type == "cuda":
            torch.cuda.synchronize()
        t = time.perf_counter()
        aux_in, f = model.encoder(self.x)
        loss = 0.0
        if self.memory:
            if self.items is None:
                self.items = F.normalize(torch.rand(CLASSES, f.shape[1], generator=self.gen), dim=1).to(self.dev)
            f, triplet, _, self.items = official(f, self.items, self.gamma)
            loss = 0.05 * triplet
        logits = F.interpolate(model.decoder(f), size=(h, w), mode="bilinear", align_corners=True)
        loss = loss + F.cross_entropy(logits, self.y, ignore_index=255)
        if model.aux is not None:
            aux = F.interpolate(model.aux(aux_in), size=(h, w), mode="bilinear", align_corners=True)
            loss = loss + 0.4 * F.cross_entropy(aux, self.y, ignore_index=255)
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        self.opt.step()
        float(loss.detach())  # wait for the step
        if self.dev.type == "cuda":
            torch.cuda.synchronize()
        return time.perf_counter() - t

    def peak(self):
        if self.dev.type == "cuda":
            return dict(peak_mb=torch.cuda.max_memory_allocated() / 1e6, peak_kind="cuda max allocated")
        return dict(peak_mb=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e3, peak_kind="peak RSS")


def main(name, batch, size, warmup, iters, device, memory):
    trainer = Trainer(name, batch, size, device, memory)
    for _ in range(warmup):
        trainer.step()
    times = sorted(trainer.step() for _ in range(iters))
    p90 = times[min(len(times), -(-len(times) * 9 // 10)) - 1]
    median = times[len(times) // 2]
    print(json.dumps(dict(**trainer.row, median_ms=1e3 * median, p90_ms=1e3 * p90, images_per_s=batch / median,
                          **trainer.peak())))


def serve(name, batch, size, warmup, device, memory):
    trainer = Trainer(name, batch, size, device, memory)
    for _ in range(warmup):
        trainer.step()
    serve_requests(lambda n: [1e3 * trainer.step() for _ in range(n)], trainer.row, trainer.peak)


if __name__ == "__main__":
    a = [v for v in sys.argv[1:] if v != "--serve"]
    if "--serve" in sys.argv[1:]:
        serve(a[0], int(a[1]), a[2], int(a[3]), a[5], a[6] == "mem")
    else:
        main(a[0], int(a[1]), a[2], int(a[3]), int(a[4]), a[5], a[6] == "mem")
