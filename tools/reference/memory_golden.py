"""Golden values for memseg's memory module, written independently of the Rust code.

Two variants:
  * official: step by step as youngsjjn/MemSeg `model/memory.py` does it (docs/reference-facts.md,
    "The memory module as the code implements it"):
    L2-normalised query, scores over the flattened batch, read weights detached, G = q + gamma*F~,
    score_query = softmax over all N positions of the batch, per-item loop with the max over all N,
    new M = normalize(M + update), TripletMarginLoss(margin=1) with mean, MSE compactness.
  * paper: the equations of section III-B literally: cosine similarity, G = F + gamma*F~ with the
    read weights not detached, per-image softmax over positions (Eq. 6), max over the assigned
    set A_j (Eq. 8), update with the raw features (Eq. 9), triplet summed over the positions of
    each image (Eq. 11) then averaged over the batch.

Inputs are formulas (shared with the Rust test) so the fixture holds outputs only.
Regenerate:  <venv>/bin/python tools/reference/memory_golden.py crates/memseg-nn/tests/fixtures/memory_golden.json
(venv: python3 -m venv <venv> && <venv>/bin/pip install torch==2.9.1)
"""
import json
import math
import sys

import torch
import torch.nn.functional as F

torch.set_default_dtype(torch.float64)  # references in f64; memseg runs in f32


def features(b, d, h, w, scale):
    i = torch.arange(b * d * h * w, dtype=torch.float64)
    return (scale * torch.sin(0.37 * i + 0.5) + 0.25 * torch.cos(1.3 * i)).reshape(b, d, h, w)


def items0(k, d):
    i = torch.arange(k * d, dtype=torch.float64)
    m = (0.5 + 0.5 * torch.sin(0.71 * i + 1.0)).reshape(k, d)
    return F.normalize(m, dim=1)


def loss_weights(n):
    i = torch.arange(n, dtype=torch.float64)
    return torch.cos(0.13 * i)


def official(feat, mem, gamma):
    b, d, h, w = feat.shape
    query = F.normalize(feat, dim=1).permute(0, 2, 3, 1)  # b,h,w,d
    q = query.reshape(b * h * w, d)
    score = q @ mem.t()
    score_query = F.softmax(score, dim=0)
    score_memory = F.softmax(score, dim=1)
    read = score_memory.detach() @ mem
    g = (q + gamma * read).reshape(b, h, w, d).permute(0, 3, 1, 2)
    _, gathering = torch.topk(score_memory, 2, dim=1)
    pos = mem[gathering[:, 0]].detach()
    neg = mem[gathering[:, 1]].detach()
    triplet = torch.nn.TripletMarginLoss(margin=1.0)(q, pos, neg)
    compact = torch.nn.MSELoss()(q, pos)
    with torch.no_grad():
        update = torch.zeros_like(mem)
        top1 = gathering[:, 0]
        for k in range(mem.shape[0]):
            idx = torch.nonzero(top1 == k).squeeze(1)
            if idx.numel() != 0:
                update[k] = torch.sum((score_query[idx, k] / torch.max(score_query[:, k])).unsqueeze(1) * q[idx].detach(), dim=0)
        new = F.normalize(update + mem, dim=1)
    return g, triplet, compact, new


def paper(feat, mem, gamma):
    b, d, h, w = feat.shape
    k_items = mem.shape[0]
    f = feat.permute(0, 2, 3, 1).reshape(b, h * w, d)  # per image, N = h*w positions
    outs, trip, comp = [], [], []
    sims = []
    for img in range(b):
        fi = f[img]
        s = (fi @ mem.t()) / (fi.norm(dim=1, keepdim=True) * mem.norm(dim=1).unsqueeze(0))  # Eq. 2
        wgt = torch.exp(s) / torch.exp(s).sum(dim=1, keepdim=True)  # Eq. 1
        read = wgt @ mem  # Eq. 3
        outs.append(fi + gamma * read)  # Eq. 4
        top = torch.topk(wgt, 2, dim=1).indices
        dp = torch.norm(fi - mem[top[:, 0]] + 1e-6, dim=1)
        dq = torch.norm(fi - mem[top[:, 1]] + 1e-6, dim=1)
        trip.append(torch.clamp(dp - dq + 1.0, min=0).sum())  # Eq. 11
        comp.append(((fi - mem[top[:, 0]]) ** 2).mean())
        sims.append((s.detach(), top[:, 0]))
    g = torch.stack(outs).reshape(b, h, w, d).permute(0, 3, 1, 2)
    triplet = torch.stack(trip).mean()
    compact = torch.stack(comp).mean()
    with torch.no_grad():
        # Eq. 6-7 per image (softmax over that image's positions), Eq. 5 assignment, Eq. 8 max
        # over A_j across the batch, Eq. 9 update with the raw features.
        v = torch.cat([torch.exp(s.t()) / torch.exp(s.t()).sum(dim=1, keepdim=True) for s, _ in sims], dim=1)  # K x (b*N)
        top1 = torch.cat([t for _, t in sims])
        fr = f.reshape(b * h * w, d)
        new = torch.zeros_like(mem)
        for j in range(k_items):
            a = torch.nonzero(top1 == j).squeeze(1)
            if a.numel() == 0:
                new[j] = F.normalize(mem[j], dim=0)
                continue
            vt = v[j, a] / v[j, a].max()
            new[j] = F.normalize(mem[j] + (vt.unsqueeze(1) * fr[a]).sum(dim=0), dim=0)
    return g, triplet, compact, new


CASES = {
    "small_b2": dict(b=2, d=8, h=3, w=4, k=5, scale=1.0),
    "d512_k24": dict(b=2, d=512, h=4, w=4, k=24, scale=1.0),
    "unassigned": dict(b=2, d=16, h=2, w=2, k=24, scale=1.0),
}


def flat(t):
    return [float(x) for x in t.detach().reshape(-1).tolist()]


def main(out):
    result = {}
    for name, c in CASES.items():
        for variant, fn in (("official", official), ("paper", paper)):
            scale = 3.0 if variant == "paper" else c["scale"]
            feat = features(c["b"], c["d"], c["h"], c["w"], scale).requires_grad_(True)
            gamma = torch.tensor([0.1], requires_grad=True)
            mem = items0(c["k"], c["d"])
            g, triplet, compact, new = fn(feat, mem, gamma)
            lw = loss_weights(g.numel()).reshape(g.shape)
            total = (g * lw).sum() + triplet + compact
            total.backward()
            assigned = len(set(torch.topk(F.normalize(feat.detach(), dim=1).permute(0, 2, 3, 1).reshape(-1, c["d"]) @ mem.t(), 1, dim=1).indices.reshape(-1).tolist()))
            result[f"{name}/{variant}"] = dict(
                **{k: v for k, v in c.items() if k != "scale"}, scale=scale, assigned_items=assigned,
                output=flat(g), triplet=float(triplet.detach()), compact=float(compact.detach()),
                new_items=flat(new), grad_features=flat(feat.grad), grad_gamma=flat(gamma.grad),
            )
            print(f"{name}/{variant}: triplet={float(triplet):.6f} compact={float(compact):.6f} items used {assigned}/{c['k']}")
    with open(out, "w") as fh:
        json.dump(result, fh)


if __name__ == "__main__":
    main(sys.argv[1])
