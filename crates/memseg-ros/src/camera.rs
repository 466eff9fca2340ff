//! A stand-in for a camera driver and a viewer, on its own ROS node: publishes frames as
//! `sensor_msgs/msg/Image` (or `CompressedImage`) and collects what the segmentation node
//! publishes. The round-trip test and `memseg ros --bench` use it.

use crate::graph::{RosContext, RosNode, RosPublisher, RosSubscription, decode_sample};
use crate::msg::{CompressedImage, Float32, Image};
use crate::rmw::{Attachment, Qos};
use anyhow::Result;
use std::sync::mpsc::{Receiver, channel};
use std::time::{Duration, Instant};

/// A message the camera received, with its attachment and arrival time.
pub struct Received<M> {
    pub msg: M,
    pub attachment: Option<Attachment>,
    pub at: Instant,
}

pub struct Camera<'a> {
    pub images: RosPublisher<Image>,
    pub compressed: RosPublisher<CompressedImage>,
    labels: Receiver<Received<Image>>,
    overlay: Receiver<Received<Image>>,
    latency: Receiver<Received<Float32>>,
    _subs: Vec<RosSubscription>,
    pub node: RosNode<'a>,
}

fn forward<M: crate::msg::Message + Send + 'static>(
    node: &RosNode<'_>,
    topic: &str,
) -> Result<(RosSubscription, Receiver<Received<M>>)> {
    let (tx, rx) = channel();
    let sub = node.subscribe::<M>(topic, Qos::reliable(10), move |s| match decode_sample::<M>(&s) {
        Ok((msg, attachment)) => {
            let _ = tx.send(Received {
                msg,
                attachment,
                at: Instant::now(),
            });
        }
        Err(e) => tracing::warn!("camera: undecodable message on {}: {e}", s.key_expr()),
    })?;
    Ok((sub, rx))
}

fn recv<T>(rx: &Receiver<T>, timeout: Duration) -> Option<T> {
    rx.recv_timeout(timeout).ok()
}

impl<'a> Camera<'a> {
    /// A node `camera` that publishes on `input` and listens to `<prefix>/labels`,
    /// `<prefix>/overlay` and `<prefix>/latency_ms`.
    pub fn new(ctx: &'a RosContext, input: &str, output_prefix: &str) -> Result<Self> {
        let node = RosNode::new(ctx, "/", "camera")?;
        // Reliable keep-all, so that Zenoh blocks rather than drops in a burst: any frame
        // the node does not answer was dropped by the node, not on the way.
        let all = Qos {
            history: crate::rmw::History::KeepAll,
            ..Qos::reliable(1)
        };
        let images = node.publisher::<Image>(input, all)?;
        let compressed = node.publisher::<CompressedImage>(input, all)?;
        let prefix = output_prefix.trim_end_matches('/');
        let (s1, labels) = forward::<Image>(&node, &format!("{prefix}/labels"))?;
        let (s2, overlay) = forward::<Image>(&node, &format!("{prefix}/overlay"))?;
        let (s3, latency) = forward::<Float32>(&node, &format!("{prefix}/latency_ms"))?;
        Ok(Self {
            images,
            compressed,
            labels,
            overlay,
            latency,
            _subs: vec![s1, s2, s3],
            node,
        })
    }

    pub fn labels(&self, timeout: Duration) -> Option<Received<Image>> {
        recv(&self.labels, timeout)
    }

    pub fn overlay(&self, timeout: Duration) -> Option<Received<Image>> {
        recv(&self.overlay, timeout)
    }

    pub fn latency(&self, timeout: Duration) -> Option<Received<Float32>> {
        recv(&self.latency, timeout)
    }
}
