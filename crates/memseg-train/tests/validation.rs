//! Validation's item usage comes from the scoring pass itself: the counts equal those of a
//! separate native-size encoder pass per image, on both engines, whether the protocol runs a
//! native-size pass (whole images, flip) or not (a resized long side, then one extra pass), and
//! the confusion matrix is the plain evaluation's.

use burn::tensor::Device;
use memseg_data::synth::SynthConfig;
use memseg_models::{BuildOptions, Segmentor, lookup};
use memseg_train::Config;
use memseg_train::data::open_splits;
use memseg_train::evaluate::{evaluate_with, evaluate_with_item_usage};
use memseg_train::inference::{Engine, InferenceConfig, Net, native_addressing};

#[test]
fn item_usage_from_the_scoring_pass_equals_a_separate_pass() {
    let dir = tempfile::tempdir().unwrap();
    let mut cfg = Config::default();
    cfg.data.root = dir.path().join("data");
    cfg.data.synth = SynthConfig {
        seed: 3,
        width: 40,
        height: 32,
        train_sequences: 1,
        val_sequences: 1,
        test_sequences: 1,
        frames_per_sequence: 3,
    };
    let splits = open_splits(&cfg).unwrap();
    let ds = splits.val.as_ref().expect("a val split");
    let device = Device::flex();
    let (spec, _) = lookup("mobilenetv2-os16-upsampling-mem").unwrap();
    let mut options = BuildOptions::new(cfg.model.classes);
    options.memory_items = 7;
    // Random initial weights (seeded): formula-filled ones give every position the same item.
    device.seed(5);
    let model = Segmentor::new(spec, &options, &device);
    let resized = InferenceConfig {
        long_side: Some(56),
        ..InferenceConfig::whole(false)
    };
    for engine in ["fast", "burn"] {
        let net = Net::new(&model, engine, memseg_runtime::WinogradPolicy::Auto).unwrap();
        let mut separate = vec![0u64; 7];
        let mut positions = 0;
        for i in 0..ds.len() {
            let ids = native_addressing(&net, &ds.load(i).unwrap().image, &device).unwrap();
            positions += ids.len();
            for id in ids {
                separate[id as usize] += 1;
            }
        }
        assert_eq!(positions, ds.len() * 2 * 3, "{engine}: 40x32 at output stride 16");
        let used = separate.iter().filter(|&&c| c > 0).count();
        eprintln!("{engine}: usage {separate:?}");
        assert!(
            used >= 2,
            "{engine}: a test that cannot tell items apart ({separate:?})"
        );
        for protocol in [InferenceConfig::whole(true), resized.clone()] {
            let (cm, usage) = evaluate_with_item_usage(&net, ds, &protocol, 7, &device).unwrap();
            assert_eq!(usage, separate, "{engine}, long side {:?}", protocol.long_side);
            assert_eq!(cm, evaluate_with(&net, ds, &protocol, None, &device).unwrap());
        }
        assert_eq!(net.classes(), cfg.model.classes);
    }
}
