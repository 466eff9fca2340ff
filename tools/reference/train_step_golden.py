"""Golden training steps: two full steps of MobileNetV2 (OS16) + Upsampling + memory in the
official variant, in PyTorch (float64), written after the official code (youngsjjn/MemSeg
tool/train_mem.py, model/*_mem.py) and semseg's SGD recipe, not after the Rust.

Recipe of each step: BN in training mode, dropout off (p = 0; masks cannot be shared across
frameworks); logits and aux logits upsampled to the input (bilinear, align_corners=True); loss =
CE(ignore 255) + 0.4 aux CE + 0.05 triplet; backward; SGD (momentum 0.9, dampening 0, weight
decay 1e-4 on every parameter) with the backbone at the poly LR and decoder + aux head at 10x,
gamma in no group (frozen, as the official configs); then the memory items := the written items.

Weights come from the formula of memseg-models/src/formula.rs (tools/reference/networks_golden.py),
the initial items from memory_golden.py's items0. What is saved, per step: the four losses; per
tensor the gradient, the weight change, the momentum buffer; the items; after the last step the
BN running statistics. BN running_var is converted to Burn's biased convention (PyTorch updates
it with the unbiased batch variance: var_b = var_u * (n - 1) / n, n = positions per channel).

Tensors with more than FULL elements are stored as a 32-row random-sign sketch (S x, with S's
signs from an integer hash both sides compute exactly): ||S(a - b)|| / ||S b|| estimates the
relative L2 difference of a and b (Johnson-Lindenstrauss), which keeps the fixture small.

Regenerate:
  <venv>/bin/python tools/reference/train_step_golden.py crates/memseg-train/tests/fixtures/train_step_golden.json
(venv: python3 -m venv <venv> && <venv>/bin/pip install torch==2.9.1)
"""
import json
import math
import os
import sys

sys.path.insert(0, os.path.dirname(__file__))
import torch  # noqa: E402
import torch.nn as nn  # noqa: E402
import torch.nn.functional as F  # noqa: E402

from memory_golden import items0, official  # noqa: E402
from networks_golden import build, fill, fnv1a  # noqa: E402

torch.set_default_dtype(torch.float64)

NAME = "mobilenetv2-os16-upsampling"
CLASSES, K = 5, 5
INPUT = (2, 3, 48, 64)
BASE_LR, HEAD_MULT, MOMENTUM, WD, POWER, TOTAL = 0.01, 10.0, 0.9, 1e-4, 0.9, 10
AUX_W, TRIPLET_W = 0.4, 0.05
FULL, ROWS = 256, 32


def sketch(name, t):
    """32 x n random signs from an integer hash of (name, row, index), times t, over sqrt(32)."""
    x = t.detach().reshape(-1)
    n = x.numel()
    i = torch.arange(n, dtype=torch.int64)
    base = fnv1a(name) & 0xFFFF
    rows = []
    for r in range(ROWS):
        h = (i * 40503 + (r + 1) * 9973 + base) & 0xFFFFFFFF
        h = ((h ^ (h >> 16)) * 0x45D9F3B) & 0xFFFFFFFF
        h = ((h ^ (h >> 16)) * 0x45D9F3B) & 0xFFFFFFFF
        h = h ^ (h >> 16)
        s = (h & 1).double() * 2 - 1
        rows.append(float((s * x).sum()) / math.sqrt(ROWS))
    return rows


def pack(name, t):
    t = t.detach().reshape(-1)
    if t.numel() <= FULL:
        return {"full": [float(v) for v in t.tolist()]}
    return {"sketch": sketch(name, t), "norm": float(t.norm())}


def batch(step):
    b, c, h, w = INPUT
    n = b * c * h * w
    i = torch.arange(n, dtype=torch.float64)
    x = (torch.sin(0.11 * i + 0.3 + step) + 0.5 * torch.cos(0.07 * i)).float().double().reshape(INPUT)
    j = torch.arange(b * h * w)
    y = ((j // 7 + 3 * step) % CLASSES).reshape(b, h, w)
    y[(j % 13 == 0).reshape(b, h, w)] = 255
    return x, y


class Model(nn.Module):
    def __init__(self):
        super().__init__()
        net = build(NAME, CLASSES)
        self.encoder, self.decoder, self.aux = net.encoder, net.decoder, net.aux
        self.decoder.dropout.p = 0.0
        self.aux.dropout.p = 0.0


def main(out):
    model = Model()
    names = fill(model)
    gamma = torch.tensor([float(torch.tensor(0.5 + 0.1 * math.sin((fnv1a("memory.gamma") % 10007) / 10007.0 * 2 * math.pi)).float())])
    mem = items0(K, 320)
    backbone = list(model.encoder.parameters())
    heads = list(model.decoder.parameters()) + list(model.aux.parameters())
    opt = torch.optim.SGD(
        [{"params": backbone, "lr": BASE_LR}, {"params": heads, "lr": BASE_LR * HEAD_MULT}],
        lr=BASE_LR, momentum=MOMENTUM, dampening=0, weight_decay=WD, nesterov=False,
    )
    params = dict(model.named_parameters())
    bns = {n: m for n, m in model.named_modules() if isinstance(m, nn.BatchNorm2d)}
    positions = {}

    def hook(name):
        def f(mod, inp, _out):
            x = inp[0]
            positions[name] = x.numel() // x.shape[1]
        return f

    for n, m in bns.items():
        m.register_forward_hook(hook(n))
    biased = {n: m.running_var.clone() for n, m in bns.items()}
    model.train()
    result = {"model": NAME, "classes": CLASSES, "items": K, "input": list(INPUT), "base_lr": BASE_LR,
              "total_iterations": TOTAL, "initial_items": [float(v) for v in mem.reshape(-1).tolist()],
              "gamma": float(gamma[0]), "names": names, "full_limit": FULL, "sketch_rows": ROWS, "steps": []}
    for step in range(2):
        x, y = batch(step)
        lr = BASE_LR * (1 - (step + 1) / TOTAL) ** POWER
        opt.param_groups[0]["lr"], opt.param_groups[1]["lr"] = lr, lr * HEAD_MULT
        w0 = {n: p.detach().clone() for n, p in params.items()}
        old_var = {n: m.running_var.clone() for n, m in bns.items()}
        opt.zero_grad()
        h, w = x.shape[2:]
        aux_in, f = model.encoder(x)
        g, triplet, compact, new = official(f, mem, gamma)
        logits = F.interpolate(model.decoder(g), size=(h, w), mode="bilinear", align_corners=True)
        aux = F.interpolate(model.aux(aux_in), size=(h, w), mode="bilinear", align_corners=True)
        main_ce = F.cross_entropy(logits, y, ignore_index=255)
        aux_ce = F.cross_entropy(aux, y, ignore_index=255)
        loss = main_ce + AUX_W * aux_ce + TRIPLET_W * triplet
        loss.backward()
        grads = {n: p.grad.detach().clone() for n, p in params.items()}
        opt.step()
        mem = new
        for n, m in bns.items():
            mom = m.momentum
            var_u = (m.running_var - (1 - mom) * old_var[n]) / mom
            npos = positions[n]
            biased[n] = (1 - mom) * biased[n] + mom * var_u * (npos - 1) / npos
        tensors = {}
        for n, p in params.items():
            tensors[n] = {
                "grad": pack(n + "/grad", grads[n]),
                "delta": pack(n + "/delta", p.detach() - w0[n]),
                "momentum": pack(n + "/momentum", opt.state[p]["momentum_buffer"]),
            }
        result["steps"].append({
            "lr": lr, "loss": float(loss), "main": float(main_ce), "aux": float(aux_ce),
            "triplet": float(triplet), "compact": float(compact),
            "items": [float(v) for v in mem.reshape(-1).tolist()], "tensors": tensors,
        })
        print(f"step {step}: lr {lr:.6f} loss {float(loss):.6f} (main {float(main_ce):.6f} aux {float(aux_ce):.6f} triplet {float(triplet):.6f})")
    result["running"] = {}
    for n, m in bns.items():
        result["running"][n + ".running_mean"] = pack(n + ".running_mean", m.running_mean)
        result["running"][n + ".running_var"] = pack(n + ".running_var", biased[n])
    with open(out, "w") as fh:
        json.dump(result, fh)
    print(f"wrote {out} ({os.path.getsize(out) / 1e6:.2f} MB)")


if __name__ == "__main__":
    main(sys.argv[1])
