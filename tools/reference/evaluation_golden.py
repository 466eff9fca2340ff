"""Golden evaluation: semseg's `test.py` protocol (long-side resize, scales, whole image or
sliding windows with mean padding, flip averaging of softmax, probabilities resized back with
bilinear half-pixel interpolation, arg-max) and the mIoU conventions, on a formula-weighted
network from networks_golden.py.

Regenerate:
  <venv>/bin/python tools/reference/evaluation_golden.py crates/memseg-train/tests/fixtures/evaluation_golden.json
"""
import json
import math
import os
import sys

import numpy as np
import torch
import torch.nn.functional as F

sys.path.insert(0, os.path.dirname(__file__))
from networks_golden import build, fill  # noqa: E402

torch.set_default_dtype(torch.float64)
MEAN = torch.tensor([123.675, 116.28, 103.53]).view(3, 1, 1)
STD = torch.tensor([58.395, 57.12, 57.375]).view(3, 1, 1)
MODEL, CLASSES, H, W = "mobilenetv2-os16-upsampling", 5, 37, 45


def image_and_label():
    i = np.arange(H * W * 3)
    img = np.round(127.5 + 120 * np.sin(0.013 * i + 0.4) * np.cos(0.0021 * i)).astype(np.float64).reshape(H, W, 3)
    j = np.arange(H * W)
    lab = ((j // 7 + (j % W) // 9) % CLASSES).astype(np.int64)
    lab[j % 23 == 0] = 255
    return img, lab


def net_process(model, img, flip):  # img: H x W x 3 on 0-255
    x = ((torch.from_numpy(img).permute(2, 0, 1) - MEAN) / STD)[None]
    with torch.no_grad():
        p = F.softmax(model(x)[3], dim=1)
        if flip:
            p = (p + F.softmax(model(x.flip(3))[3], dim=1).flip(3)) / 2
    return p[0]  # K x h x w


def scale_process(model, img, crop, stride_rate, flip):
    h, w = img.shape[:2]
    ch, cw = crop
    ph, pw = max(ch - h, 0), max(cw - w, 0)
    pt, pl = ph // 2, pw // 2
    padded = np.empty((h + ph, w + pw, 3))
    padded[:] = MEAN.view(1, 1, 3).numpy()
    padded[pt:pt + h, pl:pl + w] = img
    nh, nw = padded.shape[:2]
    sh, sw = int(math.ceil(ch * stride_rate)), int(math.ceil(cw * stride_rate))
    gh, gw = int(math.ceil(float(nh - ch) / sh) + 1), int(math.ceil(float(nw - cw) / sw) + 1)
    acc = torch.zeros(CLASSES, nh, nw)
    cnt = torch.zeros(nh, nw)
    for iy in range(gh):
        for ix in range(gw):
            ey, ex = min(iy * sh + ch, nh), min(ix * sw + cw, nw)
            y0, x0 = ey - ch, ex - cw
            acc[:, y0:ey, x0:ex] += net_process(model, padded[y0:ey, x0:ex], flip)
            cnt[y0:ey, x0:ex] += 1
    return (acc / cnt)[:, pt:pt + h, pl:pl + w]


def resize(t, h, w):  # K x h0 x w0 -> K x h x w, half-pixel bilinear
    if tuple(t.shape[1:]) == (h, w):
        return t
    return F.interpolate(t[None], size=(h, w), mode="bilinear", align_corners=False)[0]


def infer(model, img, long_side, scales, mode, crop, stride_rate, flip):
    h0, w0 = img.shape[:2]
    total = torch.zeros(CLASSES, h0, w0)
    for s in scales:
        long = (long_side or max(h0, w0)) * s
        if h0 >= w0:
            h, w = round(long), round(long / h0 * w0)
        else:
            h, w = round(long / w0 * h0), round(long)
        x = img if (h, w) == (h0, w0) else resize(torch.from_numpy(img).permute(2, 0, 1), h, w).permute(1, 2, 0).numpy()
        p = scale_process(model, x, crop, stride_rate, flip) if mode == "slide" else net_process(model, x, flip)
        total += resize(p, h0, w0)
    return total / len(scales)


def scores(pred, lab):
    k = CLASSES
    valid = lab != 255
    cm = np.bincount(lab[valid] * k + pred[valid], minlength=k * k).reshape(k, k).astype(np.float64)

    def ious(m):
        inter = np.diag(m)
        union = m.sum(1) + m.sum(0) - inter
        return inter, union

    inter, union = ious(cm)
    iou = np.where(union > 0, inter / np.maximum(union, 1), np.nan)
    r = cm.copy()
    r[0, :] = 0  # RELLIS: ground-truth class 0 ignored
    ri, ru = ious(r)
    riou = np.where(ru > 0, ri / np.maximum(ru, 1), 0.0)
    return dict(
        official=float(np.nan_to_num(iou, nan=0.0).mean()),
        present=float(np.nanmean(iou)),
        rellis19=float(riou[1:].sum() / k),
        rellis18=float(riou[1:].mean()),
    )


CASES = {
    "whole_native_flip": dict(long_side=None, scales=[1.0], mode="whole", crop=[512, 512], stride_rate=2 / 3, flip=True),
    "whole_native_noflip": dict(long_side=None, scales=[1.0], mode="whole", crop=[512, 512], stride_rate=2 / 3, flip=False),
    "long64_multiscale_flip": dict(long_side=64, scales=[0.75, 1.0, 1.25], mode="whole", crop=[512, 512], stride_rate=2 / 3, flip=True),
    "long64_slide40_flip": dict(long_side=64, scales=[1.0], mode="slide", crop=[40, 40], stride_rate=2 / 3, flip=True),
    "slide_padded_window": dict(long_side=None, scales=[1.0], mode="slide", crop=[48, 48], stride_rate=2 / 3, flip=False),
}


def main(out):
    model = build(MODEL, CLASSES).eval()
    fill(model)
    img, lab = image_and_label()
    result = dict(model=MODEL, classes=CLASSES, height=H, width=W, image=img.astype(int).reshape(-1).tolist(), label=lab.tolist(), cases={})
    for name, c in CASES.items():
        p = infer(model, img, **c)
        pred = p.argmax(0).numpy().reshape(-1)
        result["cases"][name] = dict(config=c, probabilities=[float("%.9g" % v) for v in p.reshape(-1).tolist()], prediction=pred.tolist(), scores=scores(pred, lab))
        print(name, result["cases"][name]["scores"])
    with open(out, "w") as fh:
        json.dump(result, fh)


if __name__ == "__main__":
    main(sys.argv[1])
