//! The segmentation node: takes camera frames, runs a [`Segmenter`] on the newest one, and
//! publishes the class ids as a `mono8` image, a colour overlay as `rgb8` and the per-frame
//! latency, each with the frame's header.
//!
//! Stale frames are dropped: the subscription keeps a queue of one, so while a frame is being
//! segmented only the newest arrival waits, and every frame it replaces counts as dropped.

use crate::cdr::CdrError;
use crate::graph::{RosContext, RosNode, RosPublisher, decode_sample};
use crate::msg::{CompressedImage, Float32, Header, Image, Message};
use crate::rmw::Qos;
use anyhow::Result;
use image::RgbImage;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Condvar, Mutex};
use std::time::{Duration, Instant};
use thiserror::Error;
use zenoh::sample::Sample;

/// What the node runs on each frame.
pub trait Segmenter {
    /// One class id per pixel, row-major, `width * height` of them.
    fn labels(&mut self, frame: &RgbImage) -> Result<Vec<u8>>;
    /// The frame with the labels' colours blended in.
    fn overlay(&self, frame: &RgbImage, labels: &[u8]) -> RgbImage;
}

/// Why a frame was skipped.
#[derive(Debug, Error)]
pub enum FrameError {
    #[error("undecodable message: {0}")]
    Cdr(#[from] CdrError),
    #[error("unsupported encoding '{0}' (supported: rgb8, bgr8, mono8)")]
    Encoding(String),
    #[error("empty image ({width}x{height})")]
    Empty { width: u32, height: u32 },
    #[error("step {step} is less than width {width} x {channels} channel(s)")]
    Step { step: u32, width: u32, channels: u32 },
    #[error("data has {len} bytes, expected step {step} x height {height} = {expected}")]
    DataLength {
        len: usize,
        step: u32,
        height: u32,
        expected: u64,
    },
    #[error("compressed image (format '{format}') does not decode: {reason}")]
    Compressed { format: String, reason: String },
    #[error("segmentation failed: {0}")]
    Segment(String),
}

/// An `Image` as 8-bit RGB: `rgb8` as is, `bgr8` with channels swapped, `mono8` replicated;
/// row padding (`step` beyond `width * channels`) is skipped.
pub fn image_to_rgb(img: &Image) -> Result<RgbImage, FrameError> {
    let channels: u32 = match img.encoding.as_str() {
        "rgb8" | "bgr8" => 3,
        "mono8" => 1,
        other => return Err(FrameError::Encoding(other.to_string())),
    };
    if img.width == 0 || img.height == 0 {
        return Err(FrameError::Empty {
            width: img.width,
            height: img.height,
        });
    }
    let row = img.width as u64 * channels as u64;
    if (img.step as u64) < row {
        return Err(FrameError::Step {
            step: img.step,
            width: img.width,
            channels,
        });
    }
    let expected = img.step as u64 * img.height as u64;
    if img.data.len() as u64 != expected {
        return Err(FrameError::DataLength {
            len: img.data.len(),
            step: img.step,
            height: img.height,
            expected,
        });
    }
    let (w, h) = (img.width as usize, img.height as usize);
    let mut out = Vec::with_capacity(w * h * 3);
    for r in img.data.chunks_exact(img.step as usize) {
        let r = &r[..row as usize];
        match img.encoding.as_str() {
            "rgb8" => out.extend_from_slice(r),
            "bgr8" => r
                .chunks_exact(3)
                .for_each(|p| out.extend_from_slice(&[p[2], p[1], p[0]])),
            _ => r.iter().for_each(|&v| out.extend_from_slice(&[v, v, v])),
        }
    }
    Ok(RgbImage::from_raw(w as u32, h as u32, out).expect("w * h * 3 bytes"))
}

/// A `CompressedImage` (JPEG or PNG, recognised by its magic bytes) as 8-bit RGB.
pub fn compressed_to_rgb(img: &CompressedImage) -> Result<RgbImage, FrameError> {
    image::load_from_memory(&img.data)
        .map(|d| d.to_rgb8())
        .map_err(|e| FrameError::Compressed {
            format: img.format.clone(),
            reason: e.to_string(),
        })
}

/// An `rgb8` or `mono8` image message with the given header.
pub fn image_message(header: &Header, width: u32, height: u32, encoding: &str, data: Vec<u8>) -> Image {
    let channels = if encoding == "mono8" { 1 } else { 3 };
    Image {
        header: header.clone(),
        height,
        width,
        encoding: encoding.into(),
        is_bigendian: 0,
        step: width * channels,
        data,
    }
}

#[derive(Clone, Debug)]
pub struct NodeOptions {
    pub namespace: String,
    pub name: String,
    /// The camera topic, e.g. `/camera/image_raw`.
    pub input: String,
    /// Read `sensor_msgs/msg/CompressedImage` instead of `Image`.
    pub compressed: bool,
    /// Outputs go to `<prefix>/labels`, `<prefix>/overlay`, `<prefix>/latency_ms`.
    pub output_prefix: String,
    /// Publish the overlay (it costs a blend and about 3 bytes per pixel on the wire).
    pub overlay: bool,
}

impl Default for NodeOptions {
    fn default() -> Self {
        Self {
            namespace: "/".into(),
            name: "memseg".into(),
            input: "/camera/image_raw".into(),
            compressed: false,
            output_prefix: "/memseg".into(),
            overlay: true,
        }
    }
}

/// Counters and latencies of a run.
#[derive(Clone, Debug, Default)]
pub struct Stats {
    /// Frames that arrived.
    pub received: u64,
    /// Frames segmented and published.
    pub processed: u64,
    /// Frames replaced by a newer one before they were taken (or left when the node stopped).
    pub dropped: u64,
    /// Frames that could not be decoded or segmented.
    pub bad: u64,
    /// Per processed frame: arrival to the labels being published, ms.
    pub latency_ms: Vec<f64>,
    /// Per processed frame: the segmenter's time, ms.
    pub inference_ms: Vec<f64>,
}

/// The `q`-quantile (nearest rank) of `v`; NaN when empty.
pub fn quantile(v: &[f64], q: f64) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    let mut s = v.to_vec();
    s.sort_by(|a, b| a.total_cmp(b));
    let rank = ((q * s.len() as f64).ceil() as usize).clamp(1, s.len());
    s[rank - 1]
}

/// Milliseconds with one decimal, `-` when there is no value.
pub fn ms(v: f64) -> String {
    if v.is_nan() { "-".into() } else { format!("{v:.1}") }
}

impl Stats {
    pub fn summary(&self) -> String {
        format!(
            "frames: received {}, processed {}, dropped {} (stale), bad {}; latency (arrival to labels published) median {} ms, p99 {} ms; inference median {} ms, p99 {} ms",
            self.received,
            self.processed,
            self.dropped,
            self.bad,
            ms(quantile(&self.latency_ms, 0.5)),
            ms(quantile(&self.latency_ms, 0.99)),
            ms(quantile(&self.inference_ms, 0.5)),
            ms(quantile(&self.inference_ms, 0.99)),
        )
    }
}

/// The queue of one between the Zenoh callback and the segmentation loop.
#[derive(Default)]
struct Latest {
    slot: Mutex<Option<(Sample, Instant)>>,
    ready: Condvar,
    received: AtomicU64,
    dropped: AtomicU64,
}

impl Latest {
    fn put(&self, sample: Sample) {
        self.received.fetch_add(1, Ordering::Relaxed);
        let mut slot = self.slot.lock().unwrap_or_else(|p| p.into_inner());
        if slot.replace((sample, Instant::now())).is_some() {
            self.dropped.fetch_add(1, Ordering::Relaxed);
        }
        self.ready.notify_one();
    }

    fn take(&self, wait: Duration) -> Option<(Sample, Instant)> {
        let slot = self.slot.lock().unwrap_or_else(|p| p.into_inner());
        let (mut slot, _) = self
            .ready
            .wait_timeout_while(slot, wait, |s| s.is_none())
            .unwrap_or_else(|p| p.into_inner());
        slot.take()
    }
}

struct Outputs<'a> {
    labels: RosPublisher<Image>,
    overlay: Option<RosPublisher<Image>>,
    latency: RosPublisher<Float32>,
    _node: RosNode<'a>,
}

/// Decodes one sample, segments it and publishes the results; returns the segmenter's time.
fn handle(
    sample: &Sample,
    compressed: bool,
    seg: &mut dyn Segmenter,
    out: &Outputs<'_>,
    arrived: Instant,
) -> Result<(f64, f64), FrameError> {
    let (header, frame) = if compressed {
        let (m, _) = decode_sample::<CompressedImage>(sample)?;
        let rgb = compressed_to_rgb(&m)?;
        (m.header, rgb)
    } else {
        let (m, _) = decode_sample::<Image>(sample)?;
        let rgb = image_to_rgb(&m)?;
        (m.header, rgb)
    };
    let (w, h) = frame.dimensions();
    let t = Instant::now();
    let labels = seg.labels(&frame).map_err(|e| FrameError::Segment(format!("{e:#}")))?;
    let inference_ms = t.elapsed().as_secs_f64() * 1e3;
    if labels.len() != (w * h) as usize {
        return Err(FrameError::Segment(format!(
            "the segmenter gave {} labels for a {w}x{h} frame",
            labels.len()
        )));
    }
    let publish = |r: Result<()>| {
        if let Err(e) = r {
            tracing::warn!("{e:#}");
        }
    };
    // The labels first: the overlay is for viewing and must not delay them.
    let labels = image_message(&header, w, h, "mono8", labels);
    publish(out.labels.publish(&labels));
    let latency_ms = arrived.elapsed().as_secs_f64() * 1e3;
    if let Some(p) = &out.overlay {
        let o = seg.overlay(&frame, &labels.data);
        publish(p.publish(&image_message(&header, w, h, "rgb8", o.into_raw())));
    }
    publish(out.latency.publish(&Float32 {
        data: latency_ms as f32,
    }));
    Ok((latency_ms, inference_ms))
}

/// Runs the node until `stop` is set; returns what happened.
pub fn run(ctx: &RosContext, opts: &NodeOptions, seg: &mut dyn Segmenter, stop: &AtomicBool) -> Result<Stats> {
    let node = RosNode::new(ctx, &opts.namespace, &opts.name)?;
    let prefix = opts.output_prefix.trim_end_matches('/');
    // The labels are the product: reliable keep-all, which rmw_zenoh maps to Zenoh's Block, so a
    // congested link slows the node down (and it drops stale camera frames) instead of losing
    // label maps on the way. The overlay and the latency are keep-last (Drop).
    let labels = node.publisher::<Image>(
        &format!("{prefix}/labels"),
        Qos {
            history: crate::rmw::History::KeepAll,
            ..Qos::reliable(1)
        },
    )?;
    let overlay = if opts.overlay {
        Some(node.publisher::<Image>(&format!("{prefix}/overlay"), Qos::reliable(1))?)
    } else {
        None
    };
    let latency = node.publisher::<Float32>(&format!("{prefix}/latency_ms"), Qos::reliable(10))?;
    let latest = Arc::new(Latest::default());
    let sink = latest.clone();
    let qos = Qos {
        history: crate::rmw::History::KeepLast(1),
        ..Qos::SENSOR_DATA
    };
    let sub = if opts.compressed {
        node.subscribe::<CompressedImage>(&opts.input, qos, move |s| sink.put(s))?
    } else {
        node.subscribe::<Image>(&opts.input, qos, move |s| sink.put(s))?
    };
    tracing::info!(
        "node {} subscribed to {} ({}); publishing {} (mono8 class ids){}, {} (ms)",
        node.liveliness_key(),
        sub.info.name,
        if opts.compressed {
            CompressedImage::TYPE_NAME
        } else {
            Image::TYPE_NAME
        },
        labels.info.name,
        overlay
            .as_ref()
            .map(|o| format!(", {} (rgb8 overlay)", o.info.name))
            .unwrap_or_default(),
        latency.info.name,
    );
    let out = Outputs {
        labels,
        overlay,
        latency,
        _node: node,
    };
    let mut stats = Stats::default();
    while !stop.load(Ordering::Relaxed) {
        let Some((sample, arrived)) = latest.take(Duration::from_millis(50)) else {
            continue;
        };
        match handle(&sample, opts.compressed, seg, &out, arrived) {
            Ok((latency_ms, inference_ms)) => {
                stats.processed += 1;
                stats.latency_ms.push(latency_ms);
                stats.inference_ms.push(inference_ms);
                tracing::debug!("frame {}: {latency_ms:.1} ms", stats.processed);
            }
            Err(e) => {
                stats.bad += 1;
                tracing::warn!("skipped a frame on {}: {e}", sub.info.name);
            }
        }
    }
    drop(sub);
    let left = latest.slot.lock().unwrap_or_else(|p| p.into_inner()).take().is_some();
    stats.received = latest.received.load(Ordering::Relaxed);
    stats.dropped = latest.dropped.load(Ordering::Relaxed) + left as u64;
    Ok(stats)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn img(encoding: &str, w: u32, h: u32, step: u32, data: Vec<u8>) -> Image {
        Image {
            header: Header::default(),
            height: h,
            width: w,
            encoding: encoding.into(),
            is_bigendian: 0,
            step,
            data,
        }
    }

    #[test]
    fn encodings_become_rgb_and_row_padding_is_skipped() {
        let bgr = img("bgr8", 2, 1, 8, vec![1, 2, 3, 4, 5, 6, 0xee, 0xee]);
        assert_eq!(image_to_rgb(&bgr).unwrap().into_raw(), vec![3, 2, 1, 6, 5, 4]);
        let mono = img("mono8", 2, 2, 2, vec![7, 8, 9, 10]);
        assert_eq!(
            image_to_rgb(&mono).unwrap().into_raw(),
            vec![7, 7, 7, 8, 8, 8, 9, 9, 9, 10, 10, 10]
        );
        let rgb = img("rgb8", 1, 2, 3, vec![1, 2, 3, 4, 5, 6]);
        assert_eq!(image_to_rgb(&rgb).unwrap().into_raw(), vec![1, 2, 3, 4, 5, 6]);
    }

    #[test]
    fn bad_frames_are_errors_that_name_the_problem() {
        let e = image_to_rgb(&img("rgb8", 2, 2, 6, vec![0; 11])).unwrap_err();
        assert_eq!(e.to_string(), "data has 11 bytes, expected step 6 x height 2 = 12");
        let e = image_to_rgb(&img("rgb8", 2, 2, 5, vec![0; 10])).unwrap_err();
        assert!(matches!(e, FrameError::Step { step: 5, .. }), "{e}");
        let e = image_to_rgb(&img("16UC1", 2, 2, 4, vec![0; 8])).unwrap_err();
        assert!(e.to_string().contains("'16UC1'"), "{e}");
        let e = image_to_rgb(&img("mono8", 0, 2, 0, vec![])).unwrap_err();
        assert!(matches!(e, FrameError::Empty { .. }), "{e}");
        let e = compressed_to_rgb(&CompressedImage {
            header: Header::default(),
            format: "jpeg".into(),
            data: vec![0xff, 0xd8, 0xff, 0x00],
        })
        .unwrap_err();
        assert!(e.to_string().contains("'jpeg'"), "{e}");
    }

    #[test]
    fn compressed_png_decodes_to_the_same_pixels() {
        let rgb = RgbImage::from_fn(5, 3, |x, y| image::Rgb([x as u8 * 40, y as u8 * 80, 7]));
        let mut png = Vec::new();
        rgb.write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png)
            .unwrap();
        let msg = CompressedImage {
            header: Header::default(),
            format: "png".into(),
            data: png,
        };
        assert_eq!(compressed_to_rgb(&msg).unwrap(), rgb);
    }

    #[test]
    fn quantiles_are_nearest_rank() {
        let v: Vec<f64> = (1..=100).map(f64::from).collect();
        assert_eq!(quantile(&v, 0.5), 50.0);
        assert_eq!(quantile(&v, 0.99), 99.0);
        assert_eq!(quantile(&[3.0], 0.99), 3.0);
        assert!(quantile(&[], 0.5).is_nan());
    }
}
