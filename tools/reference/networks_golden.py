"""Golden forwards of memseg's encoders and decoders, from PyTorch models written after the
official code (youngsjjn/MemSeg, semseg, HRNet-Semantic-Segmentation), not after the Rust.
The `mobilenetv2official` models follow MemSeg's model/mobilenet.py (fixed_padding of each block's
input, unpadded depthwise convolutions, its dilation loop).

Module attribute names follow memseg's struct fields so that the state_dict keys are memseg's
canonical tensor names; every tensor is set by the formula of memseg-models/src/formula.rs from
its name, so no weights are shipped. For each model the fixture holds the tensor names and
shapes (the Rust test checks zero missing and zero unused), the encoder's aux and final features,
the decoder's logits at feature resolution and the whole network's logits at input resolution.

Regenerate:
  <venv>/bin/python tools/reference/networks_golden.py crates/memseg-models/tests/fixtures/networks_golden.json
(venv: python3 -m venv <venv> && <venv>/bin/pip install torch==2.9.1)
"""
import json
import math
import sys

import torch
import torch.nn as nn
import torch.nn.functional as F

torch.set_default_dtype(torch.float64)


# ---- the formula (memseg-models/src/formula.rs) ----
def fnv1a(s):
    h = 0x811C9DC5
    for b in s.encode():
        h ^= b
        h = (h * 0x01000193) & 0xFFFFFFFF
    return h


def formula(name, shape):
    n = math.prod(shape)
    fan_in = n // shape[0] if len(shape) > 1 else 1
    phase = (fnv1a(name) % 10007) / 10007.0 * 2 * math.pi
    leaf = name.rsplit(".", 1)[-1]
    in_bn = ".bn." in name or name.startswith("bn.")
    s = torch.sin(0.37 * torch.arange(n, dtype=torch.float64) + phase)
    if in_bn and leaf == "weight":
        v = 1.0 + 0.1 * s
    elif in_bn and leaf == "bias":
        v = 0.1 * s
    elif in_bn and leaf == "running_mean":
        v = 0.1 * s
    elif in_bn and leaf == "running_var":
        v = 1.0 + 0.25 * s
    elif leaf == "gamma":
        v = 0.5 + 0.1 * s
    elif leaf == "bias":
        v = 0.05 * s
    else:
        v = s * math.sqrt(3.0 / fan_in)
    # memseg computes in f64 and stores f32
    return v.float().double().reshape(shape)


def fill(model):
    sd = model.state_dict()
    names = []
    for k, t in sd.items():
        if k.endswith("num_batches_tracked"):
            continue
        sd[k] = formula(k, list(t.shape))
        names.append([k, list(t.shape)])
    model.load_state_dict(sd)
    return names


# ---- layers ----
class ConvBn(nn.Module):
    def __init__(self, cin, cout, k, stride=1, dilation=1, groups=1, act="relu", bias=False):
        super().__init__()
        self.conv = nn.Conv2d(cin, cout, k, stride, dilation * (k - 1) // 2, dilation, groups, bias=bias)
        self.bn = nn.BatchNorm2d(cout)
        self.act = act

    def forward(self, x):
        x = self.bn(self.conv(x))
        if self.act == "relu":
            return F.relu(x)
        if self.act == "relu6":
            return F.relu6(x)
        return x


class BasicBlock(nn.Module):
    def __init__(self, cin, planes, stride, dilation, downsample):
        super().__init__()
        self.conv1 = ConvBn(cin, planes, 3, stride, dilation)
        self.conv2 = ConvBn(planes, planes, 3, 1, dilation, act=None)
        self.downsample = ConvBn(cin, planes, 1, stride, act=None) if downsample else None

    def forward(self, x):
        idt = self.downsample(x) if self.downsample is not None else x
        return F.relu(self.conv2(self.conv1(x)) + idt)


class Bottleneck(nn.Module):
    def __init__(self, cin, planes, stride, dilation, downsample):
        super().__init__()
        self.conv1 = ConvBn(cin, planes, 1)
        self.conv2 = ConvBn(planes, planes, 3, stride, dilation)
        self.conv3 = ConvBn(planes, planes * 4, 1, act=None)
        self.downsample = ConvBn(cin, planes * 4, 1, stride, act=None) if downsample else None

    def forward(self, x):
        idt = self.downsample(x) if self.downsample is not None else x
        return F.relu(self.conv3(self.conv2(self.conv1(x))) + idt)


class Stage(nn.Module):
    def __init__(self, blocks):
        super().__init__()
        self.blocks = nn.ModuleList(blocks)

    def forward(self, x):
        for b in self.blocks:
            x = b(x)
        return x


class ResNet(nn.Module):
    """torchvision layout; the official dilation: ResNet18 ("drn") dilates every conv of a stage
    and sets its strides to 1; ResNet50 (semseg) dilates conv2 and sets the downsample stride to
    1 - both are what building the stage with stride 1 and dilation d gives."""

    def __init__(self, depth, stem, os):
        super().__init__()
        (s3, d3), (s4, d4) = {8: ((1, 2), (1, 4)), 16: ((2, 1), (1, 2))}[os]
        if stem == "tv":
            self.stem = nn.ModuleList([ConvBn(3, 64, 7, 2)])
            cin = 64
        else:
            self.stem = nn.ModuleList([ConvBn(3, 64, 3, 2), ConvBn(64, 64, 3), ConvBn(64, 128, 3)])
            cin = 128
        block, n, exp = (BasicBlock, [2, 2, 2, 2], 1) if depth == 18 else (Bottleneck, [3, 4, 6, 3], 4)

        def stage(cin, planes, count, stride, dilation, nominal):
            blocks = []
            for i in range(count):
                ds = i == 0 and (nominal != 1 or cin != planes * exp)
                blocks.append(block(cin, planes, stride if i == 0 else 1, dilation, ds))
                cin = planes * exp
            return Stage(blocks), cin

        self.layer1, cin = stage(cin, 64, n[0], 1, 1, 1)
        self.layer2, cin = stage(cin, 128, n[1], 2, 1, 2)
        self.layer3, cin = stage(cin, 256, n[2], s3, d3, 2)
        self.layer4, cin = stage(cin, 512, n[3], s4, d4, 2)

    def forward(self, x):
        for s in self.stem:
            x = s(x)
        x = F.max_pool2d(x, 3, 2, 1)
        x = self.layer2(self.layer1(x))
        c3 = self.layer3(x)
        return c3, self.layer4(c3)


class InvertedResidual(nn.Module):
    def __init__(self, cin, cout, stride, t, dilation):
        super().__init__()
        hidden = cin * t
        self.expand = ConvBn(cin, hidden, 1, act="relu6") if t != 1 else None
        self.depthwise = ConvBn(hidden, hidden, 3, stride, dilation, groups=hidden, act="relu6")
        self.project = ConvBn(hidden, cout, 1, act=None)
        self.residual = stride == 1 and cin == cout

    def forward(self, x):
        y = self.expand(x) if self.expand is not None else x
        y = self.project(self.depthwise(y))
        return x + y if self.residual else y


class MobileNetV2(nn.Module):
    """features[:-1] of torchvision's MobileNetV2 dilated by CSAIL's _nostride_dilate."""

    def __init__(self, os):
        super().__init__()
        self.stem = ConvBn(3, 32, 3, 2, act="relu6")
        settings = [(1, 16, 1, 1), (6, 24, 2, 2), (6, 32, 3, 2), (6, 64, 4, 2), (6, 96, 3, 1), (6, 160, 3, 2), (6, 320, 1, 1)]
        blocks, cin, idx = [], 32, 1
        for t, c, n, s in settings:
            for r in range(n):
                blocks.append(InvertedResidual(cin, c, s if r == 0 else 1, t, 1))
                cin = c
                idx += 1
        self.blocks = nn.ModuleList(blocks)
        dil = {8: [(7, 2), (14, 4)], 16: [(14, 2)]}[os]
        for start, d in dil:
            end = 14 if start == 7 else 18
            for b in self.blocks[start - 1:end - 1]:
                conv = b.depthwise.conv
                if conv.stride == (2, 2):
                    conv.stride = (1, 1)
                    conv.dilation, conv.padding = (d // 2, d // 2), (d // 2, d // 2)
                else:
                    conv.dilation, conv.padding = (d, d), (d, d)

    def forward(self, x):
        x = self.stem(x)
        aux = None
        for i, b in enumerate(self.blocks):
            x = b(x)
            if i + 1 == 13:
                aux = x
        return aux, x


class OfficialInvertedResidual(nn.Module):
    """model/mobilenet.py's InvertedResidual: fixed_padding of the block input by the dilation,
    then the 1x1 expand, an unpadded depthwise conv and the 1x1 projection."""

    def __init__(self, cin, cout, stride, t, dilation):
        super().__init__()
        hidden = cin * t
        self.expand = ConvBn(cin, hidden, 1, act="relu6") if t != 1 else None
        self.depthwise = ConvBn(hidden, hidden, 3, stride, dilation, groups=hidden, act="relu6")
        self.depthwise.conv.padding = (0, 0)
        self.project = ConvBn(hidden, cout, 1, act=None)
        self.residual = stride == 1 and cin == cout
        self.dilation = dilation

    def forward(self, x):
        # fixed_padding(x, 3, dilation): (3 + 2 (d - 1) - 1) split evenly, d on each side.
        d = self.dilation
        y = F.pad(x, (d, d, d, d))
        y = self.expand(y) if self.expand is not None else y
        y = self.project(self.depthwise(y))
        return x + y if self.residual else y


class OfficialMobileNetV2(MobileNetV2):
    """model/mobilenet.py's MobileNetV2 (features[0:18]): the stage loop that sets stride 1 and
    the running rate once current_stride == output_stride."""

    def __init__(self, os):
        nn.Module.__init__(self)
        self.stem = ConvBn(3, 32, 3, 2, act="relu6")
        settings = [(1, 16, 1, 1), (6, 24, 2, 2), (6, 32, 3, 2), (6, 64, 4, 2), (6, 96, 3, 1), (6, 160, 3, 2), (6, 320, 1, 1)]
        blocks, cin, current_stride, rate = [], 32, 2, 1
        for t, c, n, s in settings:
            if current_stride == os:
                stride, dilation = 1, rate
                rate *= s
            else:
                stride, dilation = s, 1
                current_stride *= s
            for i in range(n):
                blocks.append(OfficialInvertedResidual(cin, c, stride if i == 0 else 1, t, dilation))
                cin = c
        self.blocks = nn.ModuleList(blocks)


class HRModule(nn.Module):
    def __init__(self, widths, blocks, outputs):
        super().__init__()
        self.branches = nn.ModuleList([nn.ModuleList([BasicBlock(w, w, 1, 1, False) for _ in range(blocks)]) for w in widths])
        fuse = []
        for to in range(outputs):
            row = []
            for fr in range(len(widths)):
                if fr == to:
                    row.append(nn.Identity())
                elif fr > to:
                    row.append(ConvBn(widths[fr], widths[to], 1, act=None))
                else:
                    steps = []
                    for k in range(to - fr):
                        last = k + 1 == to - fr
                        steps.append(ConvBn(widths[fr], widths[to] if last else widths[fr], 3, 2, act=None if last else "relu"))
                    row.append(nn.Sequential(*steps))
            fuse.append(nn.ModuleList(row))
        self.fuse = nn.ModuleList(fuse)

    def forward(self, xs):
        ys = []
        for branch, x in zip(self.branches, xs):
            for b in branch:
                x = b(x)
            ys.append(x)
        if len(ys) == 1:
            return ys
        outs = []
        for to, row in enumerate(self.fuse):
            h, w = ys[to].shape[2:]
            acc = 0
            for fr, m in enumerate(row):
                y = m(ys[fr])
                if fr > to:
                    y = F.interpolate(y, size=(h, w), mode="bilinear", align_corners=False)
                acc = acc + y
            outs.append(F.relu(acc))
        return outs


class Transition(nn.Module):
    def __init__(self, prev, widths):
        super().__init__()
        paths = []
        for i, w in enumerate(widths):
            if i < len(prev):
                paths.append(ConvBn(prev[i], w, 3) if prev[i] != w else nn.Identity())
            else:
                paths.append(ConvBn(prev[-1], w, 3, 2))
        self.paths = nn.ModuleList(paths)
        self.prev = len(prev)

    def forward(self, xs):
        return [p(xs[i] if i < self.prev else xs[-1]) for i, p in enumerate(self.paths)]


class HRNet(nn.Module):
    def __init__(self):
        super().__init__()
        self.stem = nn.ModuleList([ConvBn(3, 64, 3, 2), ConvBn(64, 64, 3, 2)])
        self.layer1 = nn.ModuleList([Bottleneck(64 if i == 0 else 256, 64, 1, 1, i == 0) for i in range(4)])
        widths = [48, 96, 192, 384]
        prev, ts, st = [256], [], []
        for branches, modules in [(2, 1), (3, 4), (4, 3)]:
            ws = widths[:branches]
            ts.append(Transition(prev, ws))
            st.append(nn.ModuleList([HRModule(ws, 4, branches) for _ in range(modules)]))
            prev = ws
        self.transitions = nn.ModuleList(ts)
        self.stages = nn.ModuleList(st)

    def forward(self, x):
        for s in self.stem:
            x = s(x)
        for b in self.layer1:
            x = b(x)
        xs = [x]
        for t, stage in zip(self.transitions, self.stages):
            xs = t(xs)
            for m in stage:
                xs = m(xs)
        h, w = xs[0].shape[2:]
        ups = [xs[0]] + [F.interpolate(y, size=(h, w), mode="bilinear", align_corners=False) for y in xs[1:]]
        f = torch.cat(ups, 1)
        return f, f


# ---- heads ----
class ClassifierBlock(nn.Module):
    def __init__(self, cin, hidden, classes):
        super().__init__()
        self.conv = ConvBn(cin, hidden, 3)
        self.dropout = nn.Dropout2d(0.1)
        self.classifier = nn.Conv2d(hidden, classes, 1)

    def forward(self, x):
        return self.classifier(self.dropout(self.conv(x)))


class Aspp(nn.Module):
    def __init__(self, cin, rates):
        super().__init__()
        self.branch1x1 = ConvBn(cin, 256, 1)
        self.atrous = nn.ModuleList([ConvBn(cin, 256, 3, 1, r) for r in rates])
        self.pooling = ConvBn(cin, 256, 1)
        self.project = ConvBn(1280, 256, 1)
        self.dropout = nn.Dropout(0.5)

    def forward(self, x):
        h, w = x.shape[2:]
        parts = [self.branch1x1(x)] + [a(x) for a in self.atrous]
        p = self.pooling(F.adaptive_avg_pool2d(x, 1))
        parts.append(F.interpolate(p, size=(h, w), mode="bilinear", align_corners=True))
        return self.dropout(self.project(torch.cat(parts, 1)))


class DeepLabV3Head(nn.Module):
    def __init__(self, cin, rates, classes):
        super().__init__()
        self.aspp = Aspp(cin, rates)
        self.cls = ClassifierBlock(256, 256, classes)

    def forward(self, x):
        return self.cls(self.aspp(x))


class PspHead(nn.Module):
    def __init__(self, cin, classes, bins=(1, 2, 3, 6)):
        super().__init__()
        self.bins = bins
        self.stages = nn.ModuleList([ConvBn(cin, cin // len(bins), 1) for _ in bins])
        self.cls = ClassifierBlock(cin * 2, 512, classes)

    def forward(self, x):
        h, w = x.shape[2:]
        parts = [x]
        for s, b in zip(self.stages, self.bins):
            parts.append(F.interpolate(s(F.adaptive_avg_pool2d(x, b)), size=(h, w), mode="bilinear", align_corners=True))
        return self.cls(torch.cat(parts, 1))


class PositionAttention(nn.Module):
    def __init__(self, c):
        super().__init__()
        self.query = nn.Conv2d(c, c // 8, 1)
        self.key = nn.Conv2d(c, c // 8, 1)
        self.value = nn.Conv2d(c, c, 1)
        self.gamma = nn.Parameter(torch.zeros(1))

    def forward(self, x):  # DANet's PAM_Module
        b, c, h, w = x.shape
        q = self.query(x).view(b, -1, h * w).permute(0, 2, 1)
        k = self.key(x).view(b, -1, h * w)
        att = F.softmax(torch.bmm(q, k), dim=-1)
        v = self.value(x).view(b, -1, h * w)
        out = torch.bmm(v, att.permute(0, 2, 1)).view(b, c, h, w)
        return self.gamma * out + x


class ChannelAttention(nn.Module):
    def __init__(self):
        super().__init__()
        self.gamma = nn.Parameter(torch.zeros(1))

    def forward(self, x):  # DANet's CAM_Module
        b, c, h, w = x.shape
        q = x.view(b, c, -1)
        energy = torch.bmm(q, q.permute(0, 2, 1))
        energy_new = torch.max(energy, -1, keepdim=True)[0].expand_as(energy) - energy
        att = F.softmax(energy_new, dim=-1)
        return self.gamma * torch.bmm(att, q).view(b, c, h, w) + x


class DanetHead(nn.Module):
    def __init__(self, cin, classes):
        super().__init__()
        inter = cin // 4
        self.reduce_position = ConvBn(cin, inter, 3)
        self.reduce_channel = ConvBn(cin, inter, 3)
        self.position = PositionAttention(inter)
        self.channel = ChannelAttention()
        self.after_position = ConvBn(inter, inter, 3)
        self.after_channel = ConvBn(inter, inter, 3)
        self.dropout = nn.Dropout2d(0.1)
        self.classifier = nn.Conv2d(inter, classes, 1)

    def forward(self, x):
        sa = self.after_position(self.position(self.reduce_position(x)))
        sc = self.after_channel(self.channel(self.reduce_channel(x)))
        return self.classifier(self.dropout(sa + sc))


class PointwiseHead(nn.Module):
    def __init__(self, c, classes):
        super().__init__()
        self.conv = ConvBn(c, c, 1, bias=True)
        self.classifier = nn.Conv2d(c, classes, 1)

    def forward(self, x):
        return self.classifier(self.conv(x))


class Segmentor(nn.Module):
    def __init__(self, encoder, decoder, aux):
        super().__init__()
        self.encoder, self.decoder, self.aux = encoder, decoder, aux

    def forward(self, x):
        h, w = x.shape[2:]
        aux_in, f = self.encoder(x)
        d = self.decoder(f)
        return aux_in, f, d, F.interpolate(d, size=(h, w), mode="bilinear", align_corners=True)


def build(name, classes):
    enc, os_, dec = name.split("-")
    os_ = int(os_[2:])
    if enc.startswith("resnet"):
        depth = 18 if enc == "resnet18" else 50
        stem = "deep" if enc == "resnet50" else "tv"
        encoder = ResNet(depth, stem, os_)
        aux_c, out_c = (256, 512) if depth == 18 else (1024, 2048)
        aux_hidden = 256
    elif enc == "mobilenetv2":
        encoder = MobileNetV2(os_)
        aux_c, out_c, aux_hidden = 96, 320, 96
    elif enc == "mobilenetv2official":
        encoder = OfficialMobileNetV2(os_)
        aux_c, out_c, aux_hidden = 96, 320, 96
    else:
        encoder = HRNet()
        aux_c, out_c = None, 720
    if dec == "upsampling":
        decoder = PointwiseHead(out_c, classes) if enc.startswith("hrnet") else ClassifierBlock(out_c, 256, classes)
    elif dec == "deeplabv3":
        decoder = DeepLabV3Head(out_c, (12, 24, 36) if os_ == 8 else (6, 12, 18), classes)
    elif dec == "pspnet":
        decoder = PspHead(out_c, classes)
    else:
        decoder = DanetHead(out_c, classes)
    aux = ClassifierBlock(aux_c, aux_hidden, classes) if aux_c else None
    return Segmentor(encoder, decoder, aux)


MODELS = [
    "resnet18-os16-upsampling",
    "resnet18-os8-deeplabv3",
    "resnet18-os16-deeplabv3",
    "resnet18-os16-pspnet",
    "resnet18-os16-danet",
    "resnet50-os8-deeplabv3",
    "resnet50tv-os16-pspnet",
    "mobilenetv2-os16-upsampling",
    "mobilenetv2-os8-deeplabv3",
    "mobilenetv2official-os16-deeplabv3",
    "mobilenetv2official-os8-deeplabv3",
    "hrnetv2w48-os4-upsampling",
]
INPUT = (1, 3, 33, 45)
CLASSES = 5


def flat(t):
    return [float("%.9g" % v) for v in t.detach().reshape(-1).tolist()]


def main(out):
    n = math.prod(INPUT)
    i = torch.arange(n, dtype=torch.float64)
    x = (torch.sin(0.11 * i + 0.3) + 0.5 * torch.cos(0.07 * i)).float().double().reshape(INPUT)
    result = {"input": list(INPUT), "classes": CLASSES, "models": {}}
    for name in MODELS:
        model = build(name, CLASSES).eval()
        names = fill(model)
        with torch.no_grad():
            aux_in, f, d, logits = model(x)
        result["models"][name] = dict(
            names=names, features=flat(f), features_shape=list(f.shape), aux_input=flat(aux_in),
            decoder=flat(d), decoder_shape=list(d.shape), logits=flat(logits),
        )
        print(f"{name}: features {list(f.shape)} decoder {list(d.shape)} |logits| {logits.norm():.4f}")
    with open(out, "w") as fh:
        json.dump(result, fh)


if __name__ == "__main__":
    main(sys.argv[1])
