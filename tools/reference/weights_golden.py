"""Golden fixtures for memseg's weight import (crates/memseg-models/tests/weights_golden.rs).

Each layout is built in PyTorch under its own key names: torchvision's ResNet18/50 and
MobileNetV2 (torchvision 0.24.1 itself), semseg's deep-stem ResNet50, the official MemSeg
MobileNetV2 (model/mobilenet.py, the jeff95.me layout), HRNet-Image-Classification's HRNetV2-W48
and a whole official MemSeg Deeplabv3_mem (ResNet18 "drn", OS16). Dilation is applied the way
the official code does it (model/deeplabv3_mem.py): ResNet18 rewrites every `conv*` of the
dilated stage, ResNet50 only `conv2`; the stride-2 `downsample.0` becomes stride 1.

Weights: the large layouts are filled by the formula of memseg-models/src/formula.rs evaluated
on each *file* key (BN tensors get the BN branch of the formula through the name
`<module>.bn.<leaf>`), so the fixture holds only (key, shape, is_bn) and the outputs; the Rust
test writes the same tensors to a safetensors file under the file keys and imports it. The
official MobileNetV2 is stored whole, with seeded random weights and BN statistics, in PyTorch's
legacy (pre-1.6) format, like the 2019 checkpoints. Two bare memory-item tensors
(`torch.save(tensor)`, zip and legacy) test `read_memory_items`.

mmsegmentation layouts (format `mmseg`): whole `EncoderDecoder`s built by mmseg 1.2.2 itself
(`mmseg.registry.MODELS`, BN instead of SyncBN), so the keys carry `backbone.`, `decode_head.`
and `auxiliary_head.` as a real mmseg checkpoint does; every tensor, heads included, is filled
by the formula. The features are mmseg's own forward (`EncoderDecoder.extract_feat`):
- `mmseg-resnetv1c50`: ResNetV1c depth 50 with `stem_channels=128` (the 3->64->64->128 deep stem
  of memseg's `resnet50`), `dilations=(1,1,2,4), strides=(1,2,1,1)` (OS8) and
  `contract_dilation=False` (memseg dilates every block of a stage); ASPPHead + FCNHead aux as
  deeplabv3_r50-d8. Features: layer3 (aux) and layer4 outputs.
- `mmseg-resnetv1c50-stem64`: the same with mmseg's default `stem_channels=64` (the
  open-mmlab resnet50_v1c layout); keys only, for the documented stem shape mismatches.
- `mmseg-mobilenetv2`: MobileNetV2 with deeplabv3_m-v2-d8's `strides=(1,2,2,1,1,1,1)`, its
  depthwise dilations then set to memseg's (CSAIL) OS8 schedule: mmseg dilates only the first
  block of a layer. Features: layer5 (block 13, aux) and layer7 outputs.
- `mmseg-hrnetv2-w48`: HRNet with fcn_hr48's `extra`, FCNHead (resize_concat) as decode head;
  features = the head's `_transform_inputs` of the four branches (720 channels at stride 4).
  Its input is 1x3x29x32 (`input` in the entry): mmseg's fuse layers upsample by 2**(j-i) and
  then resize, which equals memseg's direct resize only when each branch is exactly twice the
  next, as here (at 25x29 the branches are 7x8 and 4x4).
The script prints the model differences of mmseg's own settings against memseg (rel-L2).

mmcv-lite has no compiled ops and mmseg 1.2.2 imports `mmcv.ops` at import time (point_sample,
sigmoid_focal_loss), so `import_mmseg` puts a stub `mmcv.ops` in `sys.modules` first; none of
the modules built here uses an op.

Regenerate (torchvision and mmseg only needed here, never in CI):
  <venv>/bin/pip install --no-deps torchvision==0.24.1
  <venv>/bin/pip install mmcv-lite==2.1.0 mmengine==0.10.7 mmsegmentation==1.2.2 ftfy regex
  <venv>/bin/python tools/reference/weights_golden.py crates/memseg-models/tests/fixtures
"""
import json
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import networks_golden as ng  # noqa: E402  (sets float64 as the default dtype)

import torch  # noqa: E402
import torch.nn as nn  # noqa: E402
import torch.nn.functional as F  # noqa: E402
import torchvision  # noqa: E402
from torchvision.models.resnet import BasicBlock, Bottleneck  # noqa: E402

INPUT = (1, 3, 25, 29)
HRNET_INPUT = (1, 3, 29, 32)  # the mmseg HRNet layout's, see the docstring
CLASSES = 5


def formula_name(key, is_bn):
    mod, leaf = key.rsplit(".", 1)
    return f"{mod}.bn.{leaf}" if is_bn and ".bn." not in key and not key.startswith("bn.") else key


def bn_keys(model):
    out = set()
    for name, m in model.named_modules():
        if isinstance(m, nn.BatchNorm2d):
            for leaf in ("weight", "bias", "running_mean", "running_var", "num_batches_tracked"):
                out.add(f"{name}.{leaf}")
    return out


def fill_formula(model, damp=None):
    """Every tensor by the formula of its file key; returns [(key, shape, is_bn, formula name)].
    BN weights whose key contains `damp` take the formula's `gamma` branch (0.5 + 0.1 s) to keep
    HRNet's repeated fusion sums within float32's comfortable range."""
    bns = bn_keys(model)
    sd = model.state_dict()
    names = []
    for k, t in sd.items():
        if k.endswith("num_batches_tracked"):
            names.append([k, list(t.shape), True, k])
            continue
        fk = formula_name(k, k in bns)
        if damp and damp in k and k in bns and k.endswith(".weight"):
            fk = fk[: -len("weight")] + "gamma"
        sd[k] = ng.formula(fk, list(t.shape))
        names.append([k, list(t.shape), k in bns, fk])
    model.load_state_dict(sd)
    return names


def official_dilation(resnet, depth, os_):
    """model/deeplabv3_mem.py: 'drn' (ResNet18) dilates every conv*, 'resnet' (50) only conv2."""
    key = "conv" if depth == 18 else "conv2"
    plan = {8: [(resnet.layer3, 2), (resnet.layer4, 4)], 16: [(resnet.layer4, 2)]}[os_]
    for layer, d in plan:
        for n, m in layer.named_modules():
            if key in n:
                m.dilation, m.padding, m.stride = (d, d), (d, d), (1, 1)
            elif "downsample.0" in n:
                m.stride = (1, 1)


def resnet_forward(r, x, deep):
    if deep:
        x = F.relu(r.bn1(r.conv1(x)))
        x = F.relu(r.bn2(r.conv2(x)))
        x = F.relu(r.bn3(r.conv3(x)))
    else:
        x = F.relu(r.bn1(r.conv1(x)))
    x = F.max_pool2d(x, 3, 2, 1)
    x = r.layer2(r.layer1(x))
    c3 = r.layer3(x)
    return c3, r.layer4(c3)


def semseg_resnet50():
    """semseg's resnet50 (deep_base): conv1 3x3/2 3->64, conv2 64->64, conv3 64->128, then the
    torchvision layers with layer1 taking 128 channels."""
    r = torchvision.models.resnet50()
    r.conv1 = nn.Conv2d(3, 64, 3, 2, 1, bias=False)
    r.bn1 = nn.BatchNorm2d(64)
    r.conv2 = nn.Conv2d(64, 64, 3, 1, 1, bias=False)
    r.bn2 = nn.BatchNorm2d(64)
    r.conv3 = nn.Conv2d(64, 128, 3, 1, 1, bias=False)
    r.bn3 = nn.BatchNorm2d(128)
    r.inplanes = 128
    r.layer1 = r._make_layer(Bottleneck, 64, 3)
    # keep the registration order of semseg (conv1, bn1, conv2, bn2, conv3, bn3, layer1..., fc)
    return r


# ---- the official MemSeg MobileNetV2 (model/mobilenet.py), undilated (output stride 32) ----
class OfficialIR(nn.Module):
    def __init__(self, inp, oup, stride, t):
        super().__init__()
        hidden = inp * t
        self.res = stride == 1 and inp == oup
        if t == 1:
            self.conv = nn.Sequential(
                nn.Conv2d(hidden, hidden, 3, stride, 0, 1, groups=hidden, bias=False), nn.BatchNorm2d(hidden), nn.ReLU6(),
                nn.Conv2d(hidden, oup, 1, 1, 0, bias=False), nn.BatchNorm2d(oup))
        else:
            self.conv = nn.Sequential(
                nn.Conv2d(inp, hidden, 1, 1, 0, bias=False), nn.BatchNorm2d(hidden), nn.ReLU6(),
                nn.Conv2d(hidden, hidden, 3, stride, 0, 1, groups=hidden, bias=False), nn.BatchNorm2d(hidden), nn.ReLU6(),
                nn.Conv2d(hidden, oup, 1, 1, 0, bias=False), nn.BatchNorm2d(oup))

    def forward(self, x):
        # torchvision semantics: the depthwise conv pads its own input with zeros. The official
        # forward pads the *block input* (fixed_padding) before the 1x1 expand conv, so its border
        # is relu6(BN(0)) rather than 0 - a model difference, not an import one (docs/weights.md);
        # memseg follows torchvision, and this check is of the imported weights.
        c = self.conv
        if len(c) == 5:
            y = c[4](c[3](F.relu6(c[1](c[0](F.pad(x, (1, 1, 1, 1)))))))
        else:
            y = F.relu6(c[1](c[0](x)))
            y = F.relu6(c[4](c[3](F.pad(y, (1, 1, 1, 1)))))
            y = c[7](c[6](y))
        return x + y if self.res else y

    def forward_official(self, x):
        y = self.conv(F.pad(x, (1, 1, 1, 1)))  # fixed_padding at dilation 1, as model/mobilenet.py
        return x + y if self.res else y


class OfficialMobileNetV2(nn.Module):
    """features[0..17] as model/mobilenet.py, plus the jeff95 file's features.18 and classifier."""

    def __init__(self, classifier_classes):
        super().__init__()
        feats = [nn.Sequential(nn.Conv2d(3, 32, 3, 2, 1, bias=False), nn.BatchNorm2d(32), nn.ReLU6())]
        cin = 32
        for t, c, n, s in [(1, 16, 1, 1), (6, 24, 2, 2), (6, 32, 3, 2), (6, 64, 4, 2), (6, 96, 3, 1), (6, 160, 3, 2), (6, 320, 1, 1)]:
            for i in range(n):
                feats.append(OfficialIR(cin, c, s if i == 0 else 1, t))
                cin = c
        feats.append(nn.Sequential(nn.Conv2d(320, 1280, 1, bias=False), nn.BatchNorm2d(1280), nn.ReLU6()))
        self.features = nn.Sequential(*feats)
        self.classifier = nn.Sequential(nn.Dropout(0.2), nn.Linear(1280, classifier_classes))

    def encoder(self, x):
        aux = None
        for i in range(18):
            x = self.features[i](x)
            if i == 13:
                aux = x
        return aux, x


def torchvision_mv2_encoder(m, x):
    aux = None
    for i in range(18):
        x = m.features[i](x)
        if i == 13:
            aux = x
    return aux, x


# ---- HRNetV2-W48, HRNet-Image-Classification names ----
def cbr(cin, cout, stride, relu=True):
    layers = [nn.Conv2d(cin, cout, 3, stride, 1, bias=False), nn.BatchNorm2d(cout)]
    return nn.Sequential(*(layers + [nn.ReLU()] if relu else layers))


class HRModuleIC(nn.Module):
    def __init__(self, widths):
        super().__init__()
        self.branches = nn.ModuleList([nn.Sequential(*[BasicBlock(w, w) for _ in range(4)]) for w in widths])
        fuse = []
        for i in range(len(widths)):
            row = []
            for j in range(len(widths)):
                if j > i:
                    row.append(nn.Sequential(nn.Conv2d(widths[j], widths[i], 1, bias=False), nn.BatchNorm2d(widths[i])))
                elif j == i:
                    row.append(None)
                else:
                    steps = []
                    for k in range(i - j):
                        last = k == i - j - 1
                        steps.append(cbr(widths[j], widths[i] if last else widths[j], 2, relu=not last))
                    row.append(nn.Sequential(*steps))
            fuse.append(nn.ModuleList(row))
        self.fuse_layers = nn.ModuleList(fuse)

    def forward(self, xs):
        xs = [b(x) for b, x in zip(self.branches, xs)]
        out = []
        for i, row in enumerate(self.fuse_layers):
            h, w = xs[i].shape[2:]
            acc = 0
            for j, m in enumerate(row):
                if j == i:
                    y = xs[j]
                elif j > i:
                    y = F.interpolate(m(xs[j]), size=(h, w), mode="bilinear", align_corners=False)
                else:
                    y = m(xs[j])
                acc = acc + y
            out.append(F.relu(acc))
        return out


class HRNetIC(nn.Module):
    def __init__(self):
        super().__init__()
        self.conv1 = nn.Conv2d(3, 64, 3, 2, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(64)
        self.conv2 = nn.Conv2d(64, 64, 3, 2, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(64)
        ds = nn.Sequential(nn.Conv2d(64, 256, 1, bias=False), nn.BatchNorm2d(256))
        self.layer1 = nn.Sequential(Bottleneck(64, 64, downsample=ds), *[Bottleneck(256, 64) for _ in range(3)])
        widths = [48, 96, 192, 384]
        prev = [256]
        for s, (nb, nm) in enumerate([(2, 1), (3, 4), (4, 3)], start=2):
            ws = widths[:nb]
            paths = []
            for i, w in enumerate(ws):
                if i < len(prev):
                    paths.append(cbr(prev[i], w, 1) if prev[i] != w else None)
                else:
                    paths.append(nn.Sequential(cbr(prev[-1], w, 2)))
            setattr(self, f"transition{s - 1}", nn.ModuleList(paths))
            setattr(self, f"stage{s}", nn.Sequential(*[HRModuleIC(ws) for _ in range(nm)]))
            prev = ws

    def forward(self, x):
        x = F.relu(self.bn1(self.conv1(x)))
        x = F.relu(self.bn2(self.conv2(x)))
        xs = [self.layer1(x)]
        for s in range(2, 5):
            t = getattr(self, f"transition{s - 1}")
            xs = [(p(xs[i] if i < len(xs) else xs[-1]) if p is not None else xs[i]) for i, p in enumerate(t)]
            for m in getattr(self, f"stage{s}"):
                xs = m(xs)
        h, w = xs[0].shape[2:]
        f = torch.cat([xs[0]] + [F.interpolate(y, size=(h, w), mode="bilinear", align_corners=False) for y in xs[1:]], 1)
        return f, f


# ---- a whole official Deeplabv3_mem (ResNet18 "drn", OS16), DataParallel-saved ----
class AsppUnit(nn.Module):
    def __init__(self, cin, k, d):
        super().__init__()
        self.atrous_conv = nn.Conv2d(cin, 256, k, 1, 0 if k == 1 else d, d, bias=False)
        self.bn = nn.BatchNorm2d(256)

    def forward(self, x):
        return F.relu(self.bn(self.atrous_conv(x)))


class OfficialAspp(nn.Module):
    def __init__(self, cin, rates):
        super().__init__()
        self.aspp1 = AsppUnit(cin, 1, 1)
        self.aspp2, self.aspp3, self.aspp4 = (AsppUnit(cin, 3, r) for r in rates)
        self.global_avg_pool = nn.Sequential(nn.AdaptiveAvgPool2d(1), nn.Conv2d(cin, 256, 1, bias=False), nn.BatchNorm2d(256), nn.ReLU())
        self.conv1 = nn.Conv2d(1280, 256, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(256)

    def forward(self, x):
        parts = [self.aspp1(x), self.aspp2(x), self.aspp3(x), self.aspp4(x)]
        p = self.global_avg_pool(x)
        parts.append(F.interpolate(p, size=x.shape[2:], mode="bilinear", align_corners=True))
        return F.relu(self.bn1(self.conv1(torch.cat(parts, 1))))


def cls_block(cin, hidden, classes):
    return nn.Sequential(nn.Conv2d(cin, hidden, 3, padding=1, bias=False), nn.BatchNorm2d(hidden), nn.ReLU(),
                         nn.Dropout2d(0.1), nn.Conv2d(hidden, classes, 1))


class OfficialDeeplabMem(nn.Module):
    """Deeplabv3_mem(layers=18, backbone='drn', output_stride=16); memory.gamma; eval-mode read
    with the items given separately (they are not in the state dict)."""

    def __init__(self, classes):
        super().__init__()
        r = torchvision.models.resnet18()
        self.layer0 = nn.Sequential(r.conv1, r.bn1, nn.ReLU(), nn.MaxPool2d(3, 2, 1))
        self.layer1, self.layer2, self.layer3, self.layer4 = r.layer1, r.layer2, r.layer3, r.layer4
        self.aspp = OfficialAspp(512, (6, 12, 18))
        self.cls = cls_block(256, 256, classes)
        self.memory = nn.Module()
        self.memory.gamma = nn.Parameter(torch.ones(1) * 0.1)
        for n, m in self.layer4.named_modules():
            if "conv" in n:
                m.dilation, m.padding, m.stride = (2, 2), (2, 2), (1, 1)
            elif "downsample.0" in n:
                m.stride = (1, 1)
        self.aux = cls_block(256, 256, classes)

    def forward(self, x, items):
        h, w = x.shape[2:]
        x4 = self.layer4(self.layer3(self.layer2(self.layer1(self.layer0(x)))))
        q = F.normalize(x4, dim=1).permute(0, 2, 3, 1)
        b, hh, ww, d = q.shape
        q = q.reshape(-1, d)
        score = F.softmax(q @ items.t(), dim=1)
        g = (q + self.memory.gamma * (score @ items)).reshape(b, hh, ww, d).permute(0, 3, 1, 2)
        pred = self.cls(self.aspp(g))
        return F.interpolate(pred, size=(h, w), mode="bilinear", align_corners=True)


# ---- mmsegmentation 1.2.2: whole EncoderDecoders from mmseg's registry ----
def import_mmseg():
    """Imports mmseg with a stub `mmcv.ops` (mmcv-lite ships no compiled ops; mmseg imports a
    few at import time, and nothing built here calls one)."""
    import types

    ops = types.ModuleType("mmcv.ops")

    def missing(name):
        if name.startswith("__"):
            raise AttributeError(name)

        def f(*args, **kwargs):
            raise RuntimeError(f"mmcv.ops.{name} needs mmcv's compiled ops (mmcv-lite has none)")
        return f

    ops.__getattr__ = missing
    sys.modules["mmcv.ops"] = ops
    import mmcv
    mmcv.ops = ops
    import mmengine
    import mmseg
    from mmseg.registry import MODELS
    from mmseg.utils import register_all_modules
    register_all_modules()
    print(f"mmseg {mmseg.__version__}, mmcv {mmcv.__version__}, mmengine {mmengine.__version__}")
    return MODELS


MM_BN = dict(type="BN", requires_grad=True)


def mm_aspp(cin, aux_cin):
    """deeplabv3_r50-d8's heads (ASPPHead on the last output, FCNHead aux on the third)."""
    return dict(
        decode_head=dict(type="ASPPHead", in_channels=cin, in_index=3, channels=512, dilations=(1, 12, 24, 36),
                         dropout_ratio=0.1, num_classes=CLASSES, norm_cfg=MM_BN, align_corners=False),
        auxiliary_head=dict(type="FCNHead", in_channels=aux_cin, in_index=2, channels=256, num_convs=1,
                            concat_input=False, dropout_ratio=0.1, num_classes=CLASSES, norm_cfg=MM_BN,
                            align_corners=False))


def mm_resnetv1c50(MODELS, stem_channels=128, contract_dilation=False):
    bb = dict(type="ResNetV1c", depth=50, stem_channels=stem_channels, num_stages=4, out_indices=(0, 1, 2, 3),
              dilations=(1, 1, 2, 4), strides=(1, 2, 1, 1), norm_cfg=MM_BN, norm_eval=False, style="pytorch",
              contract_dilation=contract_dilation)
    return MODELS.build(dict(type="EncoderDecoder", backbone=bb, **mm_aspp(2048, 1024))).eval()


def mm_mobilenetv2(MODELS):
    bb = dict(type="MobileNetV2", widen_factor=1.0, strides=(1, 2, 2, 1, 1, 1, 1), dilations=(1, 1, 1, 2, 2, 4, 4),
              out_indices=(1, 2, 4, 6), norm_cfg=MM_BN)
    heads = mm_aspp(320, 96)
    heads["auxiliary_head"]["in_index"] = 2  # out_indices (1, 2, 4, 6): layer5, 96 channels
    heads["decode_head"]["in_index"] = 3
    return MODELS.build(dict(type="EncoderDecoder", backbone=bb, **heads)).eval()


def mm_csail_dilation(seg, os_):
    """memseg's (CSAIL) MobileNetV2 schedule, mobilenetv2.rs: from features[7] (and [14]) on,
    dilation d7 (d14), the formerly strided block getting half of it."""
    d7, d14 = {8: (2, 4), 16: (1, 2), 32: (1, 1)}[os_]
    index = 1
    bb = seg.backbone
    for name in bb.layers:
        for block in getattr(bb, name):
            d = d14 if index >= 14 else d7 if index >= 7 else 1
            if d > 1 and index in (7, 14):
                d //= 2
            dw = block.conv[-2].conv
            assert dw.groups == dw.in_channels and (dw.stride == (1, 1) or d == 1)
            dw.dilation, dw.padding = (d, d), (d, d)
            index += 1


def mm_hrnetv2_w48(MODELS):
    extra = dict(
        stage1=dict(num_modules=1, num_branches=1, block="BOTTLENECK", num_blocks=(4,), num_channels=(64,)),
        stage2=dict(num_modules=1, num_branches=2, block="BASIC", num_blocks=(4, 4), num_channels=(48, 96)),
        stage3=dict(num_modules=4, num_branches=3, block="BASIC", num_blocks=(4, 4, 4), num_channels=(48, 96, 192)),
        stage4=dict(num_modules=3, num_branches=4, block="BASIC", num_blocks=(4, 4, 4, 4),
                    num_channels=(48, 96, 192, 384)))
    bb = dict(type="HRNet", norm_cfg=MM_BN, norm_eval=False, extra=extra)
    head = dict(type="FCNHead", in_channels=[48, 96, 192, 384], in_index=(0, 1, 2, 3), channels=720,
                input_transform="resize_concat", kernel_size=1, num_convs=1, concat_input=False, dropout_ratio=-1,
                num_classes=CLASSES, norm_cfg=MM_BN, align_corners=False)
    return MODELS.build(dict(type="EncoderDecoder", backbone=bb, decode_head=head)).eval()


def mm_hrnet_features(seg, x):
    f = seg.decode_head._transform_inputs(seg.extract_feat(x))
    return f, f


def rel(a, b):
    return float((a - b).norm() / b.norm())


def flat(t):
    return [float("%.9g" % v) for v in t.detach().reshape(-1).tolist()]


def make_input(shape):
    n = shape[0] * shape[1] * shape[2] * shape[3]
    i = torch.arange(n, dtype=torch.float64)
    return (torch.sin(0.13 * i + 0.2) + 0.5 * torch.cos(0.05 * i)).float().double().reshape(shape)


def main(out_dir):
    x = make_input(INPUT)
    result = {"input": list(INPUT), "classes": CLASSES, "layouts": {}}

    def record(fmt, model_name, keys, aux, f, extra=None):
        entry = dict(model=model_name, keys=keys, aux=flat(aux), features=flat(f), features_shape=list(f.shape))
        entry.update(extra or {})
        result["layouts"][fmt] = entry
        print(f"{fmt}: {len(keys)} keys, features {list(f.shape)} |f| {f.norm():.4f}")

    with torch.no_grad():
        r = torchvision.models.resnet18().eval()
        keys = fill_formula(r)
        official_dilation(r, 18, 8)
        record("torchvision-resnet18", "resnet18-os8-deeplabv3", keys, *resnet_forward(r, x, False))

        r = torchvision.models.resnet50().eval()
        keys = fill_formula(r)
        official_dilation(r, 50, 8)
        record("torchvision-resnet50", "resnet50tv-os8-deeplabv3", keys, *resnet_forward(r, x, False))

        r = semseg_resnet50().eval()
        keys = fill_formula(r)
        official_dilation(r, 50, 8)
        record("semseg-resnet50", "resnet50-os8-deeplabv3", keys, *resnet_forward(r, x, True))

        m = torchvision.models.mobilenet_v2().eval()
        keys = fill_formula(m)
        record("torchvision-mobilenetv2", "mobilenetv2-os32", keys, *torchvision_mv2_encoder(m, x))

        h = HRNetIC().eval()
        keys = fill_formula(h, damp="stage")
        record("hrnetv2-w48-imagenet", "hrnetv2w48-os4-upsampling", keys, *h(x))

        o = OfficialDeeplabMem(CLASSES).eval()
        keys = [["module." + k, s, b, fk] for k, s, b, fk in fill_formula(o)]
        items = F.normalize(torch.sin(0.3 * torch.arange(7 * 512, dtype=torch.float64)).reshape(7, 512).abs() + 0.01, dim=1)
        items = items.float().double()
        logits = o(x, items)
        record("memseg-official", "resnet18-os16-deeplabv3-mem", keys, logits, logits,
               dict(memory_items=flat(items), memory_shape=list(items.shape)))

        # The official MobileNetV2 as a real file: seeded random weights, legacy format.
        torch.manual_seed(7)
        mv2 = OfficialMobileNetV2(10).float().eval()
        sd = mv2.state_dict()
        for k, t in sd.items():
            if k.endswith("running_var"):
                sd[k] = torch.rand_like(t) + 0.5
            elif k.endswith("running_mean"):
                sd[k] = 0.1 * torch.randn_like(t)
            elif k.endswith("num_batches_tracked"):
                continue
            elif t.dim() == 1:
                sd[k] = 1.0 + 0.1 * torch.randn_like(t) if k.endswith("weight") else 0.1 * torch.randn_like(t)
        mv2.load_state_dict(sd)
        path = os.path.join(out_dir, "official_mobilenetv2_legacy.pth")
        torch.save(mv2.state_dict(), path, _use_new_zipfile_serialization=False)
        mv2 = mv2.double()
        aux, f = mv2.encoder(x)
        keys = [[k, list(t.shape), False, k] for k, t in sd.items()]
        record("official-mobilenetv2", "mobilenetv2-os32", keys, aux, f, dict(file="official_mobilenetv2_legacy.pth"))

    MODELS = import_mmseg()
    with torch.no_grad():
        seg = mm_resnetv1c50(MODELS)
        keys = fill_formula(seg)
        outs = seg.extract_feat(x)
        record("mmseg-resnetv1c50", "resnet50-os8-deeplabv3", keys, outs[2], outs[3], dict(format="mmseg"))
        contracted = mm_resnetv1c50(MODELS, contract_dilation=True)
        contracted.load_state_dict(seg.state_dict())
        c = contracted.extract_feat(x)
        print(f"  model difference, mmseg contract_dilation=True (deeplabv3_r50-d8's setting): "
              f"layer3 {rel(c[2], outs[2]):.3g}, layer4 {rel(c[3], outs[3]):.3g}")

        seg = mm_resnetv1c50(MODELS, stem_channels=64)
        keys = fill_formula(seg)
        result["layouts"]["mmseg-resnetv1c50-stem64"] = dict(model="resnet50-os8-deeplabv3", format="mmseg", keys=keys)
        print(f"mmseg-resnetv1c50-stem64: {len(keys)} keys (no features)")

        seg = mm_mobilenetv2(MODELS)
        keys = fill_formula(seg)
        own = seg.extract_feat(x)
        mm_csail_dilation(seg, 8)
        outs = seg.extract_feat(x)
        record("mmseg-mobilenetv2", "mobilenetv2-os8-deeplabv3", keys, outs[2], outs[3], dict(format="mmseg"))
        print(f"  model difference, mmseg's own m-v2-d8 dilations (first block of a layer only): "
              f"layer5 {rel(own[2], outs[2]):.3g}, layer7 {rel(own[3], outs[3]):.3g}")

        seg = mm_hrnetv2_w48(MODELS)
        keys = fill_formula(seg, damp="stage")
        hx = make_input(HRNET_INPUT)
        record("mmseg-hrnetv2-w48", "hrnetv2w48-os4-upsampling", keys, *mm_hrnet_features(seg, hx),
               dict(format="mmseg", input=list(HRNET_INPUT)))
        # At the common input the branches are 7x8, 4x4, 2x2, 1x1: mmseg's fuse (upsample by 2,
        # then resize) and a direct resize, as memseg and HRNet-Semantic-Segmentation do, differ.
        direct = HRNetIC().eval()
        direct.load_state_dict({k[len("backbone."):]: v for k, v in seg.state_dict().items()
                                if k.startswith("backbone.")})
        f_mm, _ = mm_hrnet_features(seg, x)
        f_direct, _ = direct(x)
        print(f"  model difference at {list(INPUT)}, mmseg fuse vs direct resize: {rel(f_mm, f_direct):.3g}; "
              f"at {list(HRNET_INPUT)}: {rel(mm_hrnet_features(seg, hx)[0], direct(hx)[0]):.3g}")

    # Bare memory items, as the official memory_{epoch}.pt.
    mem = F.normalize(torch.rand(4, 6, generator=torch.Generator().manual_seed(3)), dim=1).float()
    torch.save(mem, os.path.join(out_dir, "memory_raw_zip.pt"))
    torch.save(mem, os.path.join(out_dir, "memory_raw_legacy.pt"), _use_new_zipfile_serialization=False)
    torch.save(mem.t().contiguous().t(), os.path.join(out_dir, "memory_raw_strided.pt"))
    result["memory_items"] = flat(mem)

    with open(os.path.join(out_dir, "weights_golden.json"), "w") as fh:
        json.dump(result, fh)


if __name__ == "__main__":
    main(sys.argv[1])
