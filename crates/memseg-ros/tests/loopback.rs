//! The node and a camera on two Zenoh sessions of this process, over loopback TCP, with a
//! stand-in segmenter: header echo, the queue of one, bad frames, the counters.
//! (crates/memseg-cli/tests/ros.rs runs the real binary as a second process.)

use anyhow::Result;
use image::RgbImage;
use memseg_ros::RosContext;
use memseg_ros::camera::Camera;
use memseg_ros::msg::{Header, Time};
use memseg_ros::node::{self, NodeOptions, Segmenter, image_message};
use memseg_ros::session::loopback_pair;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

/// Class = red channel / 64, after a pause that makes a burst pile up.
struct Slow(Duration);

impl Segmenter for Slow {
    fn labels(&mut self, frame: &RgbImage) -> Result<Vec<u8>> {
        std::thread::sleep(self.0);
        Ok(frame.pixels().map(|p| p[0] / 64).collect())
    }

    fn overlay(&self, frame: &RgbImage, _labels: &[u8]) -> RgbImage {
        frame.clone()
    }
}

fn frame(n: i32) -> memseg_ros::Image {
    let header = Header {
        stamp: Time { sec: n, nanosec: 5 },
        frame_id: format!("f{n}"),
    };
    let data: Vec<u8> = (0..8 * 4 * 3).map(|i| (i * 11 + n as usize * 3) as u8).collect();
    image_message(&header, 8, 4, "rgb8", data)
}

#[test]
fn node_answers_drops_stale_frames_and_counts_bad_ones() {
    let (a, b) = loopback_pair().unwrap();
    let (node_ctx, camera_ctx) = (RosContext::new(a, 7), RosContext::new(b, 7));
    let camera = Camera::new(&camera_ctx, "/cam", "/seg").unwrap();
    let stop = AtomicBool::new(false);
    let opts = NodeOptions {
        input: "/cam".into(),
        output_prefix: "/seg".into(),
        ..NodeOptions::default()
    };
    let mut seg = Slow(Duration::from_millis(30));
    std::thread::scope(|s| {
        let _guard = StopOnDrop(&stop);
        let node = s.spawn(|| node::run(&node_ctx, &opts, &mut seg, &stop));
        // Until the node's subscription is known here, frames go nowhere: resend.
        let until = Instant::now() + Duration::from_secs(20);
        let mut sent = 0;
        let first = loop {
            camera.images.publish(&frame(0)).unwrap();
            sent += 1;
            if let Some(r) = camera.labels(Duration::from_millis(500)) {
                break r;
            }
            assert!(Instant::now() < until, "no answer");
        };
        assert_eq!(first.msg.header, frame(0).header);
        let want: Vec<u8> = frame(0).data.chunks(3).map(|p| p[0] / 64).collect();
        assert_eq!(first.msg.data, want);
        let mut answers = 1;
        while camera.labels(Duration::from_millis(300)).is_some() {
            answers += 1;
        }
        let mut bad = frame(1);
        bad.step = 1;
        camera.images.publish(&bad).unwrap();
        // Let the node take it alone (in the burst it could be replaced, i.e. dropped).
        std::thread::sleep(Duration::from_millis(300));
        for n in 2..22 {
            camera.images.publish(&frame(n)).unwrap();
        }
        let later = 21;
        let mut last = None;
        while let Some(r) = camera.labels(Duration::from_secs(2)) {
            answers += 1;
            last = Some(r.msg.header.stamp.sec);
        }
        assert_eq!(last, Some(21), "the newest frame is always answered");
        stop.store(true, Ordering::Relaxed);
        let stats = node.join().unwrap().unwrap();
        // Frames resent before the subscription was known may not have arrived; all later ones did.
        assert!(
            stats.received <= sent + later && stats.received > later,
            "{}",
            stats.summary()
        );
        assert_eq!(stats.processed, answers);
        assert_eq!(stats.bad, 1);
        assert_eq!(stats.received, stats.processed + stats.dropped + stats.bad);
        assert!(stats.dropped >= 10, "{}", stats.summary());
        assert_eq!(stats.latency_ms.len() as u64, stats.processed);
        assert!(
            stats.inference_ms.iter().all(|&t| t >= 30.0),
            "{:?}",
            stats.inference_ms
        );
    });
}

/// The node may start before the router (or camera) it connects to: Zenoh keeps retrying.
#[test]
fn node_started_before_its_peer_connects_when_the_peer_appears() {
    use memseg_ros::session::{free_loopback_port, loopback_config, open_config};
    let endpoint = format!("tcp/127.0.0.1:{}", free_loopback_port().unwrap());
    let node_session = open_config(loopback_config(std::slice::from_ref(&endpoint), &[]).unwrap(), "node").unwrap();
    let node_ctx = RosContext::new(node_session, 0);
    let stop = AtomicBool::new(false);
    let opts = NodeOptions::default();
    let mut seg = Slow(Duration::ZERO);
    std::thread::scope(|s| {
        let _guard = StopOnDrop(&stop);
        let node = s.spawn(|| node::run(&node_ctx, &opts, &mut seg, &stop));
        std::thread::sleep(Duration::from_millis(1500));
        let camera_session =
            open_config(loopback_config(&[], std::slice::from_ref(&endpoint)).unwrap(), "camera").unwrap();
        let camera_ctx = RosContext::new(camera_session, 0);
        let camera = Camera::new(&camera_ctx, &opts.input, &opts.output_prefix).unwrap();
        let until = Instant::now() + Duration::from_secs(30);
        let answered = loop {
            camera.images.publish(&frame(1)).unwrap();
            if let Some(r) = camera.labels(Duration::from_millis(500)) {
                break r;
            }
            assert!(Instant::now() < until, "the node never connected");
        };
        assert_eq!(answered.msg.header, frame(1).header);
        stop.store(true, Ordering::Relaxed);
        node.join().unwrap().unwrap();
    });
}

/// `--compressed`: a PNG in a sensor_msgs/CompressedImage is decoded and segmented.
#[test]
fn compressed_input_is_decoded_and_answered() {
    let (a, b) = loopback_pair().unwrap();
    let (node_ctx, camera_ctx) = (RosContext::new(a, 0), RosContext::new(b, 0));
    let opts = NodeOptions {
        compressed: true,
        ..NodeOptions::default()
    };
    let camera = Camera::new(&camera_ctx, &opts.input, &opts.output_prefix).unwrap();
    let rgb = RgbImage::from_fn(16, 8, |x, y| image::Rgb([(x * 16) as u8, (y * 30) as u8, 9]));
    let mut png = Vec::new();
    rgb.write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png)
        .unwrap();
    let msg = memseg_ros::CompressedImage {
        header: frame(3).header,
        format: "png".into(),
        data: png,
    };
    let stop = AtomicBool::new(false);
    let mut seg = Slow(Duration::ZERO);
    std::thread::scope(|s| {
        let _guard = StopOnDrop(&stop);
        let node = s.spawn(|| node::run(&node_ctx, &opts, &mut seg, &stop));
        let until = Instant::now() + Duration::from_secs(20);
        let r = loop {
            camera.compressed.publish(&msg).unwrap();
            if let Some(r) = camera.labels(Duration::from_millis(500)) {
                break r;
            }
            assert!(Instant::now() < until, "no answer");
        };
        assert_eq!(r.msg.header, msg.header);
        assert_eq!((r.msg.width, r.msg.height), (16, 8));
        let want: Vec<u8> = rgb.pixels().map(|p| p[0] / 64).collect();
        assert_eq!(r.msg.data, want);
        stop.store(true, Ordering::Relaxed);
        assert_eq!(node.join().unwrap().unwrap().bad, 0);
    });
}

/// Sets the flag when dropped, so that a failing assertion does not leave the node thread of
/// a `thread::scope` running (and the test hanging).
struct StopOnDrop<'a>(&'a AtomicBool);

impl Drop for StopOnDrop<'_> {
    fn drop(&mut self) {
        self.0.store(true, Ordering::Relaxed);
    }
}

/// Whether the node, opened with `node_cfg`, answers a camera configured as rmw_zenoh's default
/// session is (a peer that gossips to the router, multicast off), both connected to a router.
fn answers_through_a_router(node_cfg: impl Fn(&str) -> zenoh::Config, wait: Duration) -> bool {
    use memseg_ros::session::{free_loopback_port, open_config};
    let router_ep = format!("tcp/127.0.0.1:{}", free_loopback_port().unwrap());
    let json = |s: String| zenoh::Config::from_json5(&s).unwrap();
    let _router = open_config(
        json(format!(
            r#"{{ mode: "router", listen: {{ endpoints: ["{router_ep}"] }}, connect: {{ endpoints: [] }},
                 scouting: {{ multicast: {{ enabled: false }} }} }}"#
        )),
        "router",
    )
    .unwrap();
    let camera_cfg = json(format!(
        r#"{{ mode: "peer", connect: {{ endpoints: ["{router_ep}"] }}, listen: {{ endpoints: ["tcp/127.0.0.1:0"] }},
             scouting: {{ multicast: {{ enabled: false }}, gossip: {{ enabled: true, target: {{ peer: ["router"] }} }} }} }}"#
    ));
    let camera_ctx = RosContext::new(open_config(camera_cfg, "camera").unwrap(), 0);
    let opts = NodeOptions::default();
    let camera = Camera::new(&camera_ctx, &opts.input, &opts.output_prefix).unwrap();
    let node_ctx = RosContext::new(open_config(node_cfg(&router_ep), "node").unwrap(), 0);
    let stop = AtomicBool::new(false);
    let mut seg = Slow(Duration::ZERO);
    std::thread::scope(|s| {
        let _guard = StopOnDrop(&stop);
        s.spawn(|| node::run(&node_ctx, &opts, &mut seg, &stop).unwrap());
        let until = Instant::now() + wait;
        while Instant::now() < until {
            camera.images.publish(&frame(10)).unwrap();
            if camera
                .labels(Duration::from_millis(500))
                .is_some_and(|r| r.msg.header == frame(10).header)
            {
                return true;
            }
        }
        false
    })
}

/// Beside `rmw_zenohd`: a client node reaches rmw_zenoh-like peers through the router; the
/// built-in config (a peer without gossip) does not, which is why docs/deployment.md says to
/// use a client config there.
#[test]
fn through_a_router_a_client_node_answers_and_a_gossipless_peer_does_not() {
    let client = |ep: &str| {
        zenoh::Config::from_json5(&format!(
            r#"{{ mode: "client", connect: {{ endpoints: ["{ep}"] }}, scouting: {{ multicast: {{ enabled: false }} }} }}"#
        ))
        .unwrap()
    };
    assert!(answers_through_a_router(client, Duration::from_secs(20)), "client node");
    let builtin =
        |ep: &str| memseg_ros::session::loopback_config(&[ep.to_string()], &["tcp/127.0.0.1:0".into()]).unwrap();
    // A client does not open at all while its router is unreachable (Zenoh's client default).
    let dead = format!("tcp/127.0.0.1:{}", memseg_ros::session::free_loopback_port().unwrap());
    assert!(memseg_ros::session::open_config(client(&dead), "client").is_err());
    assert!(
        !answers_through_a_router(builtin, Duration::from_secs(4)),
        "the gossip-less peer now works through a router: update the docs"
    );
}
