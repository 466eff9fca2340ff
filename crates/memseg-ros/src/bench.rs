//! Latency and dropped frames of the node under a camera stream: the node runs on one Zenoh
//! session, a [`Camera`] on another, both in this process and connected over loopback TCP, so
//! every frame is CDR-encoded, sent through the Zenoh stack, decoded, segmented, and the labels
//! come back the same way.

use crate::camera::Camera;
use crate::graph::RosContext;
use crate::msg::{Header, Time};
use crate::node::{self, NodeOptions, Segmenter, Stats, image_message, quantile};
use anyhow::{Result, bail};
use std::collections::HashMap;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

#[derive(Clone, Debug)]
pub struct BenchOptions {
    pub frames: usize,
    pub width: u32,
    pub height: u32,
    /// Frames per second the camera sends at; 0 sends the next frame when the previous one's
    /// labels are back (latency without queueing).
    pub fps: f64,
    /// Frames sent before the measured ones (first-touch allocations, thread pools).
    pub warmup: usize,
}

#[derive(Clone, Debug)]
pub struct BenchReport {
    pub sent: usize,
    /// Frames whose labels came back.
    pub answered: usize,
    /// Camera publish to labels received, per answered frame (ms).
    pub round_trip_ms: Vec<f64>,
    /// The node's own counters (warm-up frames included).
    pub node: Stats,
    pub wall_s: f64,
}

impl BenchReport {
    pub fn summary(&self, opts: &BenchOptions) -> String {
        let rate = if opts.fps > 0.0 {
            format!("{:.1} frames/s offered", opts.fps)
        } else {
            "closed loop (next frame after the previous labels)".to_string()
        };
        format!(
            "{}x{} rgb8 frames, {rate}: sent {}, labels back for {} ({:.1}%), {:.2} frames/s answered\n\
             round trip camera -> labels: median {} ms, p99 {} ms\n\
             node: {}",
            opts.width,
            opts.height,
            self.sent,
            self.answered,
            100.0 * self.answered as f64 / self.sent.max(1) as f64,
            self.answered as f64 / self.wall_s.max(1e-9),
            node::ms(quantile(&self.round_trip_ms, 0.5)),
            node::ms(quantile(&self.round_trip_ms, 0.99)),
            self.node.summary()
        )
    }
}

/// A deterministic test pattern: smooth colour ramps with a moving bright square, so consecutive
/// frames differ (no caching anywhere can help).
pub fn pattern(width: u32, height: u32, index: usize) -> Vec<u8> {
    let (w, h) = (width as usize, height as usize);
    let mut data = Vec::with_capacity(w * h * 3);
    let (sx, sy) = ((index * 7) % w.max(1), (index * 5) % h.max(1));
    for y in 0..h {
        for x in 0..w {
            let inside = x.abs_diff(sx) < w / 8 && y.abs_diff(sy) < h / 8;
            if inside {
                data.extend_from_slice(&[250, 250, 240]);
            } else {
                data.extend_from_slice(&[
                    (x * 255 / w.max(1)) as u8,
                    (y * 255 / h.max(1)) as u8,
                    ((x + y + index) % 256) as u8,
                ]);
            }
        }
    }
    data
}

/// Runs the node (`opts`, `seg`) on `node_ctx` against a camera on `camera_ctx`.
pub fn run(
    node_ctx: &RosContext,
    camera_ctx: &RosContext,
    opts: &NodeOptions,
    seg: &mut (dyn Segmenter + Send),
    bench: &BenchOptions,
) -> Result<BenchReport> {
    if bench.frames == 0 {
        bail!("--bench needs at least one frame");
    }
    let camera = Camera::new(camera_ctx, &opts.input, &opts.output_prefix)?;
    let stop = AtomicBool::new(false);
    std::thread::scope(|scope| {
        let node = scope.spawn(|| node::run(node_ctx, opts, seg, &stop));
        // Stop the node even if driving the camera panics, or the scope would wait forever.
        struct StopOnDrop<'a>(&'a AtomicBool);
        impl Drop for StopOnDrop<'_> {
            fn drop(&mut self) {
                self.0.store(true, Ordering::Relaxed);
            }
        }
        let guard = StopOnDrop(&stop);
        let result = drive(&camera, bench);
        drop(guard);
        let stats = node.join().map_err(|_| anyhow::anyhow!("the node thread panicked"))??;
        let (sent, round_trip_ms, wall_s) = result?;
        Ok(BenchReport {
            sent,
            answered: round_trip_ms.len(),
            round_trip_ms,
            node: stats,
            wall_s,
        })
    })
}

/// Sends the frames and collects the round trips: (frames sent, round trips in ms, seconds).
fn drive(camera: &Camera<'_>, b: &BenchOptions) -> Result<(usize, Vec<f64>, f64)> {
    let frame = |i: usize| {
        let header = Header {
            stamp: Time {
                sec: 1_000_000 + i as i32,
                nanosec: 0,
            },
            frame_id: "bench".into(),
        };
        image_message(&header, b.width, b.height, "rgb8", pattern(b.width, b.height, i))
    };
    // Wait until the node answers (its subscription and the camera's may take a moment to
    // meet), using warm-up frames.
    let ready_by = Instant::now() + Duration::from_secs(30);
    let mut warm = 0;
    let mut i = 0;
    while warm < b.warmup.max(1) {
        if Instant::now() > ready_by {
            bail!("the node did not answer within 30 s");
        }
        camera.images.publish(&frame(i))?;
        i += 1;
        if camera.labels(Duration::from_secs(5)).is_some() {
            warm += 1;
        }
    }
    while camera.labels(Duration::from_millis(200)).is_some() {}
    let first = i;
    let mut sent_at: HashMap<i32, Instant> = HashMap::new();
    let mut round_trips = Vec::new();
    let start = Instant::now();
    let period = (b.fps > 0.0).then(|| Duration::from_secs_f64(1.0 / b.fps));
    // True when labels came (a late warm-up frame's are not timed).
    let mut collect = |camera: &Camera<'_>, wait: Duration, sent_at: &HashMap<i32, Instant>| {
        let Some(r) = camera.labels(wait) else {
            return false;
        };
        if let Some(t0) = sent_at.get(&r.msg.header.stamp.sec) {
            round_trips.push(r.at.duration_since(*t0).as_secs_f64() * 1e3);
        }
        true
    };
    for n in 0..b.frames {
        let msg = frame(first + n);
        sent_at.insert(msg.header.stamp.sec, Instant::now());
        camera.images.publish(&msg)?;
        match period {
            Some(p) => {
                let due = start + p * (n as u32 + 1);
                while let Some(left) = due.checked_duration_since(Instant::now()) {
                    collect(camera, left, &sent_at);
                }
            }
            None => {
                collect(camera, Duration::from_secs(10), &sent_at);
            }
        }
    }
    // The last frames' labels are still on their way.
    while collect(camera, Duration::from_secs(2), &sent_at) {}
    Ok((b.frames, round_trips, start.elapsed().as_secs_f64()))
}
