//! Evaluation-time inference as the official `test_mem.py` (semseg) does it: resize so the long
//! side has a given length, for each scale run the network on the whole image or on sliding
//! windows, average the softmax with the mirrored image's, resize the probabilities back to the
//! original size (bilinear, half-pixel centres), average over scales, then take the arg-max.

use anyhow::{Result, bail};
use burn::tensor::activation::softmax;
use burn::tensor::{Device, Int, Tensor, TensorData};
use image::RgbImage;
use memseg_data::augment::{MEAN, linear_taps, normalize_hwc, normalize_rgb, resize_bilinear};
use memseg_models::Segmentor;
use serde::{Deserialize, Serialize};

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct InferenceConfig {
    /// Resize so that the long side has this many pixels (688 for RUGD, 960 for RELLIS in the
    /// official evaluation); `None` keeps the native size.
    pub long_side: Option<usize>,
    /// Scales applied to the (long-side-resized) image; the probabilities are averaged.
    pub scales: Vec<f32>,
    /// Average the softmax of the image and of its mirror.
    pub flip: bool,
    /// `"whole"` or `"slide"`.
    pub mode: String,
    /// Sliding-window size (height, width).
    pub crop: [usize; 2],
    /// Window stride as a fraction of the window (the official 2/3).
    pub stride_rate: f32,
}

impl Default for InferenceConfig {
    fn default() -> Self {
        Self {
            long_side: None,
            scales: vec![1.0],
            flip: true,
            mode: "whole".into(),
            crop: [512, 512],
            stride_rate: 2.0 / 3.0,
        }
    }
}

impl InferenceConfig {
    /// The whole image at native size, one scale, with or without flip averaging.
    pub fn whole(flip: bool) -> Self {
        Self {
            flip,
            ..Self::default()
        }
    }

    pub fn validate(&self) -> Result<()> {
        if self.scales.is_empty() || self.scales.iter().any(|s| !s.is_finite() || *s <= 0.0) {
            bail!("inference scales must be positive and at least one");
        }
        if !["whole", "slide"].contains(&self.mode.as_str()) {
            bail!("inference mode '{}': expected 'whole' or 'slide'", self.mode);
        }
        if self.mode == "slide"
            && (self.crop[0] < 8 || self.crop[1] < 8 || !(self.stride_rate > 0.0 && self.stride_rate <= 1.0))
        {
            bail!("sliding window needs a crop of at least 8 x 8 and a stride rate in (0, 1]");
        }
        Ok(())
    }

    pub fn describe(&self) -> String {
        let size = self
            .long_side
            .map(|l| format!("long side {l}"))
            .unwrap_or_else(|| "native size".into());
        let mode = if self.mode == "slide" {
            format!(
                "sliding {}x{} windows, stride {:.2}",
                self.crop[0], self.crop[1], self.stride_rate
            )
        } else {
            "whole image".into()
        };
        format!(
            "{size}, scales {:?}, {mode}, flip {}",
            self.scales,
            if self.flip { "on" } else { "off" }
        )
    }
}

/// What runs the network: Burn's forward (`Segmentor`) or memseg's own runtime (`FastModel`,
/// the default on the CPU). Both give logits at the input size, B x K x H x W.
pub trait Engine {
    fn classes(&self) -> usize;
    fn logits(&self, x: Tensor<4>) -> Tensor<4>;

    /// [`Self::logits`] and, for a network with memory, the item each encoder position
    /// addresses most, in (n, y, x) order, from one encoder pass.
    fn logits_and_addressing(&self, x: Tensor<4>) -> (Tensor<4>, Option<Vec<u32>>) {
        (self.logits(x), None)
    }

    /// The addressing alone (the encoder and the memory's scores, no decoder).
    fn addressing(&self, _x: Tensor<4>) -> Option<Vec<u32>> {
        None
    }
}

/// Item ids of an addressing tensor, in (n, y, x) order.
fn item_ids(addressing: Tensor<3, Int>) -> Vec<u32> {
    let ids = addressing
        .into_data()
        .convert::<i64>()
        .try_to_vec::<i64>()
        .expect("int ids");
    ids.into_iter().map(|i| i as u32).collect()
}

/// A tensor as the runtime's NHWC map, and the device to return results to.
fn to_feat(x: Tensor<4>) -> (memseg_runtime::Feat, Device) {
    let [n, c, h, w] = x.dims();
    let device = x.device();
    let values = x.into_data().convert::<f32>().try_to_vec::<f32>().expect("f32 input");
    (memseg_runtime::Feat::from_nchw(n, c, h, w, &values), device)
}

/// The runtime's NHWC map as an NCHW tensor on `device`.
fn from_feat(out: memseg_runtime::Feat, device: &Device) -> Tensor<4> {
    let [n, c, h, w] = [out.n, out.c, out.h, out.w];
    Tensor::from_data(TensorData::new(out.to_nchw(), [n, c, h, w]), device)
}

impl Engine for Segmentor {
    fn classes(&self) -> usize {
        self.classes
    }

    fn logits(&self, x: Tensor<4>) -> Tensor<4> {
        self.forward(x)
    }

    fn logits_and_addressing(&self, x: Tensor<4>) -> (Tensor<4>, Option<Vec<u32>>) {
        let (logits, addressing) = self.forward_and_addressing(x);
        (logits, addressing.map(item_ids))
    }

    fn addressing(&self, x: Tensor<4>) -> Option<Vec<u32>> {
        Segmentor::addressing(self, x).map(item_ids)
    }
}

impl Engine for memseg_runtime::FastModel {
    fn classes(&self) -> usize {
        self.classes
    }

    fn logits(&self, x: Tensor<4>) -> Tensor<4> {
        let (x, device) = to_feat(x);
        from_feat(memseg_runtime::FastModel::logits(self, &x), &device)
    }

    fn logits_and_addressing(&self, x: Tensor<4>) -> (Tensor<4>, Option<Vec<u32>>) {
        let (x, device) = to_feat(x);
        let (out, ids) = memseg_runtime::FastModel::logits_and_addressing(self, &x);
        (from_feat(out, &device), ids)
    }

    fn addressing(&self, x: Tensor<4>) -> Option<Vec<u32>> {
        self.memory_addressing(&to_feat(x).0)
    }
}

/// The engine a command runs: `"fast"` (memseg's runtime, compiled from the model with the
/// given Winograd policy) or `"burn"` (the Burn module itself).
pub enum Net<'a> {
    Burn(&'a Segmentor),
    Fast(Box<memseg_runtime::FastModel>),
}

impl<'a> Net<'a> {
    pub fn new(model: &'a Segmentor, engine: &str, winograd: memseg_runtime::WinogradPolicy) -> anyhow::Result<Self> {
        match engine {
            "fast" => Ok(Net::Fast(Box::new(memseg_runtime::FastModel::compile_with(
                model, winograd,
            )))),
            "burn" => Ok(Net::Burn(model)),
            other => anyhow::bail!("--engine {other}: expected fast or burn"),
        }
    }
}

impl Engine for Net<'_> {
    fn classes(&self) -> usize {
        match self {
            Net::Burn(m) => Engine::classes(*m),
            Net::Fast(f) => Engine::classes(f.as_ref()),
        }
    }

    fn logits(&self, x: Tensor<4>) -> Tensor<4> {
        match self {
            Net::Burn(m) => Engine::logits(*m, x),
            Net::Fast(f) => Engine::logits(f.as_ref(), x),
        }
    }

    fn logits_and_addressing(&self, x: Tensor<4>) -> (Tensor<4>, Option<Vec<u32>>) {
        match self {
            Net::Burn(m) => Engine::logits_and_addressing(*m, x),
            Net::Fast(f) => Engine::logits_and_addressing(f.as_ref(), x),
        }
    }

    fn addressing(&self, x: Tensor<4>) -> Option<Vec<u32>> {
        match self {
            Net::Burn(m) => Engine::addressing(*m, x),
            Net::Fast(f) => Engine::addressing(f.as_ref(), x),
        }
    }
}

/// Bilinear resize of K x H x W planes with half-pixel centres (PyTorch `align_corners=False`,
/// OpenCV INTER_LINEAR), no antialiasing.
pub fn resize_planes(src: &[f32], k: usize, h: usize, w: usize, nh: usize, nw: usize) -> Vec<f32> {
    if (h, w) == (nh, nw) {
        return src.to_vec();
    }
    let xs = linear_taps(w, nw);
    let mut out = vec![0.0; k * nh * nw];
    for (y, &(y0, y1, ty)) in linear_taps(h, nh).iter().enumerate() {
        for c in 0..k {
            let plane = &src[c * h * w..(c + 1) * h * w];
            for (x, &(x0, x1, tx)) in xs.iter().enumerate() {
                let top = plane[y0 * w + x0] + (plane[y0 * w + x1] - plane[y0 * w + x0]) * tx;
                let bot = plane[y1 * w + x0] + (plane[y1 * w + x1] - plane[y1 * w + x0]) * tx;
                out[c * nh * nw + y * nw + x] = top + (bot - top) * ty;
            }
        }
    }
    out
}

/// Class probabilities (B x K x H x W) of B normalised CHW images of one size; with `flip`, the
/// average of each image's and its mirror's softmax (the official evaluation).
pub fn probabilities_batch(
    model: &dyn Engine,
    chw: Vec<f32>,
    batch: usize,
    height: usize,
    width: usize,
    flip: bool,
    device: &Device,
) -> Tensor<4> {
    probabilities_and_addressing(model, chw, batch, height, width, flip, false, device).0
}

/// [`probabilities_batch`], and with `addressed` the item addressing of the unflipped pass
/// (`None` without memory or when not asked for).
#[allow(clippy::too_many_arguments)]
fn probabilities_and_addressing(
    model: &dyn Engine,
    chw: Vec<f32>,
    batch: usize,
    height: usize,
    width: usize,
    flip: bool,
    addressed: bool,
    device: &Device,
) -> (Tensor<4>, Option<Vec<u32>>) {
    let x = Tensor::<4>::from_data(TensorData::new(chw, [batch, 3, height, width]), device);
    let (logits, addressing) = if addressed {
        model.logits_and_addressing(x.clone())
    } else {
        (model.logits(x.clone()), None)
    };
    let p = softmax(logits, 1);
    if !flip {
        return (p, addressing);
    }
    (
        (p + softmax(model.logits(x.flip([3])), 1).flip([3])).div_scalar(2.0),
        addressing,
    )
}

/// Arg-max class per pixel of a B x K x H x W tensor (B x H x W ids, batch-major).
pub fn argmax_ids(p: Tensor<4>) -> Vec<u8> {
    let data = p.argmax(1).into_data();
    data.convert::<i64>()
        .try_to_vec::<i64>()
        .expect("argmax gives integers")
        .into_iter()
        .map(|v| v as u8)
        .collect()
}

/// Softmax probabilities (K x h x w) of an H x W x 3 image on the 0-255 scale, and with
/// `addressed` the unflipped pass's item addressing.
fn net_probabilities(
    model: &dyn Engine,
    hwc: &[f32],
    h: usize,
    w: usize,
    flip: bool,
    addressed: bool,
    device: &Device,
) -> (Vec<f32>, Option<Vec<u32>>) {
    let (p, addressing) = probabilities_and_addressing(model, normalize_hwc(hwc), 1, h, w, flip, addressed, device);
    let p = p
        .into_data()
        .convert::<f32>()
        .try_to_vec::<f32>()
        .expect("f32 probabilities");
    (p, addressing)
}

/// The official `scale_process`: pad to at least the window with the mean (half before, half
/// after), slide windows at ceil(crop * stride_rate) steps with the last window flush with the
/// border, average overlapping probabilities, remove the padding.
fn slide_probabilities(
    model: &dyn Engine,
    hwc: &[f32],
    h: usize,
    w: usize,
    k: usize,
    cfg: &InferenceConfig,
    device: &Device,
) -> Vec<f32> {
    let [ch, cw] = cfg.crop;
    let (ph, pw) = (ch.saturating_sub(h), cw.saturating_sub(w));
    let (pt, pl) = (ph / 2, pw / 2);
    let (nh, nw) = (h + ph, w + pw);
    let mut padded = vec![0.0; nh * nw * 3];
    for y in 0..nh {
        for x in 0..nw {
            let d = (y * nw + x) * 3;
            if y >= pt && y < pt + h && x >= pl && x < pl + w {
                let s = ((y - pt) * w + (x - pl)) * 3;
                padded[d..d + 3].copy_from_slice(&hwc[s..s + 3]);
            } else {
                padded[d..d + 3].copy_from_slice(&MEAN);
            }
        }
    }
    let (sh, sw) = (
        ((ch as f32) * cfg.stride_rate).ceil() as usize,
        ((cw as f32) * cfg.stride_rate).ceil() as usize,
    );
    let grid = |size: usize, crop: usize, stride: usize| (size.saturating_sub(crop)).div_ceil(stride) + 1;
    let (gh, gw) = (grid(nh, ch, sh), grid(nw, cw, sw));
    let mut acc = vec![0.0f32; k * nh * nw];
    let mut count = vec![0.0f32; nh * nw];
    for iy in 0..gh {
        for ix in 0..gw {
            let ey = (iy * sh + ch).min(nh);
            let ex = (ix * sw + cw).min(nw);
            let (y0, x0) = (ey - ch, ex - cw);
            let mut win = vec![0.0; ch * cw * 3];
            for y in 0..ch {
                let s = ((y0 + y) * nw + x0) * 3;
                win[y * cw * 3..(y + 1) * cw * 3].copy_from_slice(&padded[s..s + cw * 3]);
            }
            let (p, _) = net_probabilities(model, &win, ch, cw, cfg.flip, false, device);
            for c in 0..k {
                for y in 0..ch {
                    for x in 0..cw {
                        acc[c * nh * nw + (y0 + y) * nw + x0 + x] += p[c * ch * cw + y * cw + x];
                    }
                }
            }
            for y in 0..ch {
                for x in 0..cw {
                    count[(y0 + y) * nw + x0 + x] += 1.0;
                }
            }
        }
    }
    let mut out = vec![0.0; k * h * w];
    for c in 0..k {
        for y in 0..h {
            for x in 0..w {
                let s = (y + pt) * nw + x + pl;
                out[c * h * w + y * w + x] = acc[c * nh * nw + s] / count[s];
            }
        }
    }
    out
}

/// Class probabilities (K x H x W at the image's own size) under the protocol `cfg`.
pub fn infer_probabilities(model: &dyn Engine, image: &RgbImage, cfg: &InferenceConfig, device: &Device) -> Vec<f32> {
    infer_probabilities_and_addressing(model, image, cfg, device).0
}

/// [`infer_probabilities`], and the item addressing of the image at its own size, unflipped,
/// when the protocol runs that pass (a whole-image scale that keeps the native size) and the
/// network has memory: statistics over the split then cost no extra encoder pass.
pub fn infer_probabilities_and_addressing(
    model: &dyn Engine,
    image: &RgbImage,
    cfg: &InferenceConfig,
    device: &Device,
) -> (Vec<f32>, Option<Vec<u32>>) {
    let (h0, w0) = (image.height() as usize, image.width() as usize);
    let k = model.classes();
    let src: Vec<f32> = image.as_raw().iter().map(|&v| v as f32).collect();
    let mut total = vec![0.0f32; k * h0 * w0];
    let mut native_addressing = None;
    for &s in &cfg.scales {
        let long = cfg.long_side.unwrap_or(h0.max(w0)) as f32 * s;
        // semseg: the long side becomes `long`, the short side round(long / long0 * short0).
        let (h, w) = if h0 >= w0 {
            (long.round() as usize, (long / h0 as f32 * w0 as f32).round() as usize)
        } else {
            ((long / w0 as f32 * h0 as f32).round() as usize, long.round() as usize)
        };
        let (h, w) = (h.max(1), w.max(1));
        let img = if (h, w) == (h0, w0) {
            src.clone()
        } else {
            resize_bilinear(&src, w0, h0, w, h)
        };
        let p = if cfg.mode == "slide" {
            slide_probabilities(model, &img, h, w, k, cfg, device)
        } else {
            let native = (h, w) == (h0, w0) && native_addressing.is_none();
            let (p, addressing) = net_probabilities(model, &img, h, w, cfg.flip, native, device);
            native_addressing = native_addressing.or(addressing);
            p
        };
        let back = resize_planes(&p, k, h, w, h0, w0);
        for (t, v) in total.iter_mut().zip(back) {
            *t += v;
        }
    }
    let n = cfg.scales.len() as f32;
    total.iter_mut().for_each(|v| *v /= n);
    (total, native_addressing)
}

/// The item each encoder position addresses most for an image at its own size (`None` without
/// memory): the encoder and the memory's scores only.
pub fn native_addressing(model: &dyn Engine, image: &RgbImage, device: &Device) -> Option<Vec<u32>> {
    let (h, w) = (image.height() as usize, image.width() as usize);
    model.addressing(Tensor::<4>::from_data(
        TensorData::new(normalize_rgb(image), [1, 3, h, w]),
        device,
    ))
}

/// Arg-max class per pixel of K x H x W probabilities.
pub fn argmax_planes(p: &[f32], k: usize, h: usize, w: usize, device: &Device) -> Vec<u8> {
    argmax_ids(Tensor::<4>::from_data(
        TensorData::new(p.to_vec(), [1, k, h, w]),
        device,
    ))
}
