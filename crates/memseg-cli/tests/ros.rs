//! `memseg ros` as a second process: this test is the camera (and the viewer) on a loopback-only
//! Zenoh session; the node is the `memseg` binary, started with a checkpoint. Frames go out as
//! sensor_msgs/Image with rmw_zenoh's key expressions and attachments, labels come back the
//! same way, and the node's liveliness tokens are queried as a ROS graph cache would.

#![cfg(unix)]

use burn::module::{Module, ModuleMapper, Param};
use burn::tensor::{Device, Tensor};
use image::RgbImage;
use memseg_data::palette::Palette;
use memseg_ros::RosContext;
use memseg_ros::camera::Camera;
use memseg_ros::graph::liveliness_tokens;
use memseg_ros::msg::{Header, Image, Message, Time};
use memseg_ros::node::image_message;
use memseg_ros::rmw::Attachment;
use memseg_ros::session::{free_loopback_port, loopback_config, open_config};
use memseg_runtime::{FastModel, Feat};
use memseg_train::Config;
use memseg_train::checkpoint::{self, CheckpointMeta};
use std::io::Read;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

/// Zeroes the classifiers' biases: an untrained network's arg-max is then decided by its
/// (input-dependent) features rather than by one bias, so the labels vary with the content.
struct ZeroClassifierBias(Vec<String>);

impl ModuleMapper for ZeroClassifierBias {
    fn enter_module(&mut self, name: &str, _container: &str) {
        self.0.push(name.to_string());
    }

    fn exit_module(&mut self, _name: &str, _container: &str) {
        self.0.pop();
    }

    fn map_float<const D: usize>(&mut self, p: Param<Tensor<D>>) -> Param<Tensor<D>> {
        let name = self.0.join(".");
        let (id, t, mapper) = p.consume();
        let t = if name.contains("classifier") && name.ends_with("bias") {
            t.zeros_like()
        } else {
            t
        };
        Param::from_mapped_value(id, t, mapper)
    }
}

/// A model-only checkpoint of a small untrained network (seeded, so deterministic).
/// Burn Flex draws parameters from one process-wide generator: the two tests here build their
/// models at the same time, and interleaved draws gave one of them other weights now and then
/// (once a network whose label map was constant). Seeding and building hold this lock.
static RNG_LOCK: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn tiny_checkpoint(dir: &Path) -> PathBuf {
    let mut cfg = Config::default();
    cfg.model.name = "mobilenetv2-os16-upsampling".into();
    let device = Device::flex();
    let model = {
        let _lock = RNG_LOCK.lock().unwrap_or_else(|e| e.into_inner());
        device.seed(1);
        checkpoint::build_model(&cfg, &device).unwrap()
    }
    .map(&mut ZeroClassifierBias(Vec::new()));
    let palette = Palette::rugd();
    let meta = CheckpointMeta {
        config: cfg,
        epoch: 0,
        iteration: 0,
        batch_in_epoch: 0,
        class_names: palette.classes.iter().map(|c| c.name.clone()).collect(),
        class_colors: palette.classes.iter().map(|c| c.color).collect(),
        val_miou: None,
        best_miou: None,
        best_iteration: None,
        finished: true,
        loss_scale: None,
    };
    let out = dir.join("ckpt");
    checkpoint::save(&out, &model, &meta).unwrap();
    out
}

/// Kills the node if the test fails half-way.
struct Node(Option<Child>);

impl Drop for Node {
    fn drop(&mut self) {
        if let Some(c) = self.0.as_mut() {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

/// Blocks of pseudo-random colours: strong local contrast, so that even an untrained network's
/// arg-max varies across the frame.
fn frame_rgb(w: u32, h: u32, seed: u32) -> RgbImage {
    RgbImage::from_fn(w, h, |x, y| {
        let block = (x / 8) * 1009 + (y / 8) * 7919 + seed * 104_729;
        let r = block.wrapping_mul(2_654_435_761).rotate_left(13);
        image::Rgb([r as u8, (r >> 8) as u8, (r >> 16) as u8])
    })
}

fn header(sec: i32, frame_id: &str) -> Header {
    Header {
        stamp: Time {
            sec,
            nanosec: 123_456_789,
        },
        frame_id: frame_id.into(),
    }
}

/// The frame as the camera sends it in `encoding`, and the RGB image the node should see.
fn encode(rgb: &RgbImage, encoding: &str, h: &Header) -> (Image, RgbImage) {
    let (w, ht) = rgb.dimensions();
    match encoding {
        "rgb8" => (image_message(h, w, ht, "rgb8", rgb.as_raw().clone()), rgb.clone()),
        "bgr8" => {
            let data = rgb.pixels().flat_map(|p| [p[2], p[1], p[0]]).collect();
            (image_message(h, w, ht, "bgr8", data), rgb.clone())
        }
        "mono8" => {
            let data: Vec<u8> = rgb.pixels().map(|p| p[0]).collect();
            let seen = RgbImage::from_fn(w, ht, |x, y| {
                let v = data[(y * w + x) as usize];
                image::Rgb([v, v, v])
            });
            (image_message(h, w, ht, "mono8", data), seen)
        }
        other => panic!("{other}"),
    }
}

fn wait_for_tokens(ctx: &RosContext, needles: &[String], timeout: Duration) -> Vec<String> {
    let until = Instant::now() + timeout;
    loop {
        let keys = liveliness_tokens(ctx.session(), "@ros2_lv/0/**", Duration::from_secs(2)).unwrap();
        if needles.iter().all(|n| keys.iter().any(|k| k.contains(n.as_str()))) {
            return keys;
        }
        assert!(
            Instant::now() < until,
            "liveliness tokens {needles:?} not seen; alive: {keys:#?}"
        );
        std::thread::sleep(Duration::from_millis(200));
    }
}

#[test]
fn node_round_trip_over_loopback_zenoh() {
    let dir = tempfile::tempdir().unwrap();
    let ckpt = tiny_checkpoint(dir.path());
    let (model, _) = checkpoint::load(&ckpt, &Device::flex()).unwrap();
    let fast = FastModel::compile(&model);
    let expected = |rgb: &RgbImage| {
        let x = memseg_data::augment::normalize_rgb(rgb);
        fast.predict(&Feat::from_nchw(1, 3, rgb.height() as usize, rgb.width() as usize, &x))
    };

    // The camera listens on a free loopback port; the node connects to it.
    let endpoint = format!("tcp/127.0.0.1:{}", free_loopback_port().unwrap());
    let session = open_config(loopback_config(&[], std::slice::from_ref(&endpoint)).unwrap(), "test").unwrap();
    let ctx = RosContext::new(session, 0);
    let camera = Camera::new(&ctx, "/camera/image_raw", "/memseg").unwrap();

    let child = Command::new(env!("CARGO_BIN_EXE_memseg"))
        .args(["ros", "--run", ckpt.to_str().unwrap(), "--input", "/camera/image_raw"])
        .args([
            "--output-prefix",
            "/memseg",
            "--domain",
            "0",
            "--node-name",
            "segmenter",
        ])
        .args(["--connect", &endpoint, "--listen", "tcp/127.0.0.1:0"])
        .env_remove("ZENOH_SESSION_CONFIG_URI")
        .env_remove("ZENOH_CONFIG_OVERRIDE")
        .env_remove("ROS_DOMAIN_ID")
        .env("MEMSEG_LOG", "warn")
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("memseg runs");
    let mut node = Node(Some(child));
    // Drain stderr on a thread so that the node can never block on a full pipe.
    let mut stderr = node.0.as_mut().unwrap().stderr.take().unwrap();
    let stderr = std::thread::spawn(move || {
        let mut s = String::new();
        let _ = stderr.read_to_string(&mut s);
        s
    });

    // The node's tokens, as `ros2 node list` / `ros2 topic list` would find them.
    let image_type = format!("sensor_msgs::msg::dds_::Image_/{}", Image::TYPE_HASH);
    let keys = wait_for_tokens(
        &ctx,
        &[
            "/NN/%/%/segmenter".into(),
            format!("/MS/%/%/segmenter/%camera%image_raw/{image_type}/2::,1:,:,:,,"),
            format!("/MP/%/%/segmenter/%memseg%labels/{image_type}/::2,:,:,:,,"),
            format!("/MP/%/%/segmenter/%memseg%overlay/{image_type}/::,1:,:,:,,"),
            "/MP/%/%/segmenter/%memseg%latency_ms/std_msgs::msg::dds_::Float32_/RIHS01_7170d3d8f841f7be3172ce5f4f59f3a4d7f63b0447e8b33327601ad64d83d6e2/::,10:,:,:,,".into(),
        ],
        Duration::from_secs(120),
    );
    // The node token is @ros2_lv/0/<zid>/<nid>/<nid>/NN/...; its entities share zid and nid.
    let nn = keys.iter().find(|k| k.ends_with("/NN/%/%/segmenter")).unwrap();
    let parts: Vec<&str> = nn.split('/').collect();
    assert_eq!(parts.len(), 9, "{nn}");
    assert_eq!((parts[0], parts[1]), ("@ros2_lv", "0"));
    assert_eq!(parts[3], parts[4], "a node's id is its nid: {nn}");
    assert_ne!(
        parts[2],
        ctx.session().zid().to_string(),
        "the node has its own session"
    );
    let prefix = format!("@ros2_lv/0/{}/{}/", parts[2], parts[3]);
    let own: Vec<&String> = keys.iter().filter(|k| k.starts_with(&prefix)).collect();
    assert_eq!(own.len(), 5, "node, 3 publishers, 1 subscription: {own:#?}");

    let (w, h) = (64u32, 48u32);
    let mut resent = 0u64;
    let mut sent = 0u64;
    let mut labels_seen = 0u64;

    // The first frame may go out before the node's subscription has reached this session:
    // resend it until answered.
    let first = frame_rgb(w, h, 0);
    let (msg, _) = encode(&first, "rgb8", &header(100, "warmup"));
    let until = Instant::now() + Duration::from_secs(30);
    loop {
        camera.images.publish(&msg).unwrap();
        resent += 1;
        if let Some(r) = camera.labels(Duration::from_secs(3)) {
            labels_seen += 1;
            assert_eq!(r.msg.header, msg.header);
            break;
        }
        assert!(Instant::now() < until, "the node never answered");
    }
    while camera.labels(Duration::from_millis(500)).is_some() {
        labels_seen += 1;
    }
    while camera.overlay(Duration::from_millis(100)).is_some() {}
    while camera.latency(Duration::from_millis(100)).is_some() {}

    // One frame per encoding, distinct stamps and frame ids: header echoed, labels equal the
    // in-process runtime's on the same pixels.
    for (i, encoding) in ["rgb8", "bgr8", "mono8"].into_iter().enumerate() {
        let rgb = frame_rgb(w, h, 1 + i as u32);
        let hdr = header(200 + i as i32, &format!("cam_{encoding}"));
        let (msg, seen) = encode(&rgb, encoding, &hdr);
        camera.images.publish(&msg).unwrap();
        sent += 1;
        let r = camera.labels(Duration::from_secs(30)).expect("labels");
        labels_seen += 1;
        let l = &r.msg;
        assert_eq!(l.header, hdr, "{encoding}: header echoed");
        assert_eq!((l.width, l.height, l.step), (w, h, w), "{encoding}");
        assert_eq!(l.encoding, "mono8");
        let want = expected(&seen);
        assert_eq!(l.data.len(), want.len());
        let differ = l.data.iter().zip(&want).filter(|(a, b)| a != b).count();
        assert_eq!(
            differ,
            0,
            "{encoding}: {differ} of {} labels differ from FastModel::predict",
            want.len()
        );
        if encoding == "bgr8" {
            // The network tells the channel orders apart, so a missed swap would show.
            let swapped = RgbImage::from_fn(w, h, |x, y| {
                let p = rgb.get_pixel(x, y).0;
                image::Rgb([p[2], p[1], p[0]])
            });
            assert_ne!(expected(&swapped), want);
        }
        let mut distinct = want.clone();
        distinct.sort();
        distinct.dedup();
        assert!(
            distinct.len() >= 2,
            "a constant label map would prove little: {distinct:?}"
        );
        let a: Attachment = r.attachment.expect("rmw_zenoh attachment on the labels");
        assert!(a.sequence_number >= 2, "sequence numbers start at 1 and count up");
        let o = camera.overlay(Duration::from_secs(10)).expect("overlay");
        assert_eq!(o.msg.header, hdr);
        assert_eq!(
            (o.msg.encoding.as_str(), o.msg.step, o.msg.data.len()),
            ("rgb8", 3 * w, (3 * w * h) as usize)
        );
        let lat = camera.latency(Duration::from_secs(10)).expect("latency");
        assert!(lat.msg.data > 0.0 && lat.msg.data < 30_000.0, "{}", lat.msg.data);
    }

    // Bad frames are counted and skipped; the node answers the next good one.
    let hdr = header(300, "bad");
    let mut short = encode(&frame_rgb(w, h, 9), "rgb8", &hdr).0;
    short.data.pop();
    let mut float = encode(&frame_rgb(w, h, 9), "rgb8", &hdr).0;
    float.encoding = "32FC1".into();
    let corrupt = vec![0x00, 0x01, 0x00, 0x00, 0xde, 0xad];
    for bytes in [short.encode(), float.encode(), corrupt] {
        camera.images.publish_bytes(bytes).unwrap();
        sent += 1;
        // One at a time: a bad frame replaced by the next one would count as dropped instead.
        std::thread::sleep(Duration::from_millis(300));
    }
    let good = header(301, "after_bad");
    camera
        .images
        .publish(&encode(&frame_rgb(w, h, 10), "rgb8", &good).0)
        .unwrap();
    sent += 1;
    let r = camera
        .labels(Duration::from_secs(30))
        .expect("the node survives bad frames");
    labels_seen += 1;
    assert_eq!(r.msg.header, good);

    // A burst much faster than the network: the queue of one keeps only the newest frame, so
    // the last one is always answered and most of the others are dropped.
    let (bw, bh) = (256u32, 192u32);
    let burst = 30;
    for n in 0..burst {
        let hdr = header(400 + n, &format!("burst_{n}"));
        camera
            .images
            .publish(&encode(&frame_rgb(bw, bh, n as u32), "rgb8", &hdr).0)
            .unwrap();
    }
    sent += burst as u64;
    let mut answered = Vec::new();
    while let Some(r) = camera.labels(Duration::from_secs(5)) {
        labels_seen += 1;
        answered.push(r.msg.header.frame_id.clone());
    }
    assert_eq!(answered.last().map(String::as_str), Some("burst_29"), "{answered:?}");
    assert!(answered.len() < burst as usize, "no frame was dropped: {answered:?}");

    // Ctrl-C: the node prints its counters and exits cleanly.
    let mut child = node.0.take().unwrap();
    // SAFETY: signalling our own child process by its id.
    unsafe {
        libc::kill(child.id() as i32, libc::SIGINT);
    }
    let until = Instant::now() + Duration::from_secs(20);
    let status = loop {
        if let Some(s) = child.try_wait().unwrap() {
            break s;
        }
        assert!(Instant::now() < until, "the node did not stop on SIGINT");
        std::thread::sleep(Duration::from_millis(50));
    };
    let mut out = String::new();
    child.stdout.take().unwrap().read_to_string(&mut out).unwrap();
    let err = stderr.join().unwrap();
    assert!(status.success(), "exit {status:?}\nstdout: {out}\nstderr: {err}");
    assert!(!err.contains("panicked"), "{err}");
    let count = |what: &str| -> u64 {
        let at = out.find(what).unwrap_or_else(|| panic!("no '{what}' in {out}")) + what.len();
        out[at..]
            .trim_start()
            .split(|c: char| !c.is_ascii_digit())
            .next()
            .unwrap()
            .parse()
            .unwrap()
    };
    let (received, processed, dropped, bad) = (count("received"), count("processed"), count("dropped"), count("bad"));
    // Of the frames resent until the first answer, at least that one arrived; all later ones did.
    assert!(
        received > sent && received <= sent + resent,
        "sent {sent} + {resent}: {out}"
    );
    assert_eq!(processed, labels_seen, "{out}");
    assert_eq!(bad, 3, "{out}");
    assert_eq!(received, processed + dropped + bad, "{out}");
    assert!(dropped >= 1, "{out}");
    assert!(out.contains("p99"), "{out}");
    for reason in [
        "data has 9215 bytes, expected step 192 x height 48 = 9216",
        "unsupported encoding '32FC1'",
        "CDR buffer truncated",
    ] {
        assert!(err.contains(reason), "no '{reason}' in the node's log:\n{err}");
    }
}

/// A model, a topic name or a Zenoh config that is wrong gives one error line and a non-zero
/// exit before the node joins the graph.
#[test]
fn ros_refuses_bad_arguments_with_one_line() {
    let dir = tempfile::tempdir().unwrap();
    let ckpt = tiny_checkpoint(dir.path());
    let missing_cfg = dir.path().join("missing.json5");
    let cases: [(Vec<&str>, &[&str]); 4] = [
        (
            vec!["--run", "/nonexistent/run"],
            &["/nonexistent/run", "no checkpoint"],
        ),
        (
            vec!["--run", ckpt.to_str().unwrap(), "--input", "camera//image raw"],
            &["not a valid ROS topic name"],
        ),
        (
            vec![
                "--run",
                ckpt.to_str().unwrap(),
                "--zenoh-config",
                missing_cfg.to_str().unwrap(),
            ],
            &["missing.json5", "cannot read Zenoh config"],
        ),
        (
            vec!["--run", ckpt.to_str().unwrap(), "--connect", "127.0.0.1:7447"],
            &["expected a Zenoh endpoint"],
        ),
    ];
    for (args, needles) in cases {
        let out = Command::new(env!("CARGO_BIN_EXE_memseg"))
            .arg("ros")
            .args(&args)
            .env_remove("ZENOH_SESSION_CONFIG_URI")
            .env("MEMSEG_LOG", "error")
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success(), "{args:?} succeeded");
        assert!(!err.contains("panicked"), "{args:?}: {err}");
        let line = err
            .lines()
            .find(|l| l.starts_with("error:"))
            .unwrap_or_else(|| panic!("{args:?}: {err}"));
        for n in needles {
            assert!(line.contains(n), "{args:?}: '{line}' lacks '{n}'");
        }
    }
}
