"""Reads a `memseg weights export` safetensors file into the PyTorch models of
networks_golden.py (state dict keys = memseg canonical names, strict) and compares their logits
for the fixed input with the logits memseg wrote next to the export (`--logits`).

Regenerate / rerun (docs/weights.md):
  memseg weights export --checkpoint RUN --out D/m.safetensors --logits D/m.json
  <venv>/bin/python tools/reference/export_roundtrip.py D/m.safetensors D/m.json
Needs only torch and numpy (the safetensors header is parsed here).
"""
import json
import os
import struct
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import networks_golden as ng  # noqa: E402
import torch  # noqa: E402
import torch.nn.functional as F  # noqa: E402


def read_safetensors(path):
    with open(path, "rb") as fh:
        n = struct.unpack("<Q", fh.read(8))[0]
        header = json.loads(fh.read(n))
        data = fh.read()
    meta = header.pop("__metadata__", {})
    out = {}
    for k, v in header.items():
        assert v["dtype"] == "F32", k
        a, b = v["data_offsets"]
        out[k] = torch.from_numpy(np.frombuffer(data[a:b], dtype="<f4").copy()).reshape(v["shape"]).double()
    return out, meta


def main(st_path, logits_path):
    tensors, meta = read_safetensors(st_path)
    ref = json.load(open(logits_path))
    name = ref["model"]
    memory = name.endswith("-mem")
    model = ng.build(name[: -len("-mem")] if memory else name, ref["classes"]).eval()
    sd = {k: v for k, v in tensors.items() if not k.startswith("memory.")}
    own = model.state_dict()
    for k in own:  # torch keeps num_batches_tracked; memseg has no counterpart
        if k.endswith("num_batches_tracked"):
            sd[k] = own[k]
    model.load_state_dict(sd, strict=True)
    _, _, h, w = ref["input"]
    n = 3 * h * w
    i = torch.arange(n, dtype=torch.float64)
    x = (torch.sin(0.13 * i + 0.2) + 0.5 * torch.cos(0.05 * i)).float().double().reshape(1, 3, h, w)
    with torch.no_grad():
        _, f = model.encoder(x)
        if memory:  # the official read: G = normalize(F) + gamma * softmax(q M^T) M
            items, gamma = tensors["memory.items"], tensors["memory.gamma"]
            q = F.normalize(f, dim=1).permute(0, 2, 3, 1)
            b, hh, ww, d = q.shape
            q = q.reshape(-1, d)
            g = q + gamma * (F.softmax(q @ items.t(), dim=1) @ items)
            f = g.reshape(b, hh, ww, d).permute(0, 3, 1, 2)
        logits = F.interpolate(model.decoder(f), size=(h, w), mode="bilinear", align_corners=True)
    ours = torch.tensor(ref["logits"], dtype=torch.float64).reshape(logits.shape)
    rel = ((ours - logits).norm() / logits.norm()).item()
    print(f"{name}: {len(tensors)} tensors loaded strictly; logits {list(logits.shape)}: "
          f"relative {rel:.3e}, max abs {(ours - logits).abs().max().item():.3e} (metadata {meta})")
    return rel


if __name__ == "__main__":
    sys.exit(0 if main(sys.argv[1], sys.argv[2]) < 1e-5 else 1)
