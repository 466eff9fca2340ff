//! Adding a network follows one checklist (docs/models.md, "Adding a network"). The places that
//! match on the kinds (`Segmentor::new`, the cost walk, the fast runtime, the ONNX exporter) fail
//! to compile when a kind is missing; this test covers the places that would skip a new kind
//! silently: the registry, the PyTorch golden fixture (which is also what proves the formula's
//! `VARIANTS` list drops the new module's enum names: the golden demands zero missing and zero
//! unused tensor names), and the golden's own test list.

use memseg_models::lookup;
use memseg_models::registry::{DecoderKind, EncoderKind, REGISTRY};

/// Position of each kind in `ALL`: a new variant breaks this match, which leads here.
fn encoder_position(k: EncoderKind) -> usize {
    match k {
        EncoderKind::ResNet18 => 0,
        EncoderKind::ResNet50 => 1,
        EncoderKind::ResNet50Torchvision => 2,
        EncoderKind::MobileNetV2 => 3,
        EncoderKind::MobileNetV2Official => 4,
        EncoderKind::HrNetW48 => 5,
    }
}

fn decoder_position(k: DecoderKind) -> usize {
    match k {
        DecoderKind::Upsampling => 0,
        DecoderKind::DeepLabV3 => 1,
        DecoderKind::PspNet => 2,
        DecoderKind::DaNet => 3,
    }
}

/// The models of tests/fixtures/networks_golden.json.
fn golden_models() -> Vec<String> {
    let fixture: serde_json::Value =
        serde_json::from_str(include_str!("fixtures/networks_golden.json")).expect("fixture parses");
    fixture["models"].as_object().expect("models").keys().cloned().collect()
}

#[test]
fn every_kind_is_listed_registered_and_has_a_golden() {
    for (i, k) in EncoderKind::ALL.into_iter().enumerate() {
        assert_eq!(encoder_position(k), i, "EncoderKind::ALL lists {k:?} out of place");
    }
    for (i, k) in DecoderKind::ALL.into_iter().enumerate() {
        assert_eq!(decoder_position(k), i, "DecoderKind::ALL lists {k:?} out of place");
    }
    let golden: Vec<_> = golden_models()
        .iter()
        .map(|name| lookup(name).unwrap_or_else(|e| panic!("golden model {name}: {e}")).0)
        .collect();
    for k in EncoderKind::ALL {
        assert!(REGISTRY.iter().any(|e| e.encoder == k), "{k:?} has no REGISTRY entry");
        assert!(
            golden.iter().any(|s| s.encoder == k),
            "{k:?} has no model in networks_golden.json: add it to tools/reference/networks_golden.py"
        );
    }
    for k in DecoderKind::ALL {
        assert!(REGISTRY.iter().any(|e| e.decoder == k), "{k:?} has no REGISTRY entry");
        assert!(
            golden.iter().any(|s| s.decoder == k),
            "{k:?} has no model in networks_golden.json: add it to tools/reference/networks_golden.py"
        );
    }
}

#[test]
fn every_golden_model_has_its_test() {
    let tests = include_str!("networks_golden.rs");
    for name in golden_models() {
        assert!(
            tests.contains(&format!("check(\"{name}\")")),
            "networks_golden.json has {name}, but tests/networks_golden.rs never checks it"
        );
    }
}
