//! Parameter counts against the paper's Table I, and forward shapes.

use burn::tensor::{Device, Distribution, Tensor};
use memseg_models::cost::CostScope;
use memseg_models::{BuildOptions, Segmentor, lookup};
use memseg_nn::dist::Group;

fn count(name: &str, classes: usize) -> usize {
    let (spec, _) = lookup(name).unwrap();
    let model = Segmentor::new(spec, &BuildOptions::new(classes), &Device::flex());
    model.num_trainable_params()
}

#[test]
fn table_one_parameter_counts() {
    // Paper Table I, 24 RUGD classes, aux head included; memory adds only gamma.
    for (name, paper) in [
        ("resnet18-os16-upsampling", 12.96),
        ("resnet18-os16-pspnet", 16.77),
        ("resnet18-os16-deeplabv3", 16.5),
        ("resnet18-os16-danet", 13.27),
        ("resnet18-os8-deeplabv3", 16.5),
        ("resnet50-os8-deeplabv3", 42.13),
        ("mobilenetv2-os16-upsampling", 2.64),
        ("hrnetv2w48-os4-upsampling", 65.86),
    ] {
        let without = count(name, 24);
        let with = count(&format!("{name}-mem"), 24);
        assert_eq!(with, without + 1, "{name}: memory must add exactly gamma");
        let m = without as f64 / 1e6;
        assert!((m - paper).abs() < 0.005, "{name}: {m:.4}M vs paper {paper}M");
    }
    // Exact values, worked out by hand in docs/fidelity.md.
    assert_eq!(count("resnet18-os16-upsampling", 24), 12_959_344);
    assert_eq!(count("resnet18-os16-deeplabv3", 24), 16_501_360);
    assert_eq!(count("mobilenetv2-os16-upsampling", 24), 2_641_136);
    assert_eq!(count("resnet18-os16-pspnet", 24), 16_768_112);
    assert_eq!(count("resnet18-os16-danet", 24), 13_272_338);
    assert_eq!(count("resnet50-os8-deeplabv3", 24), 42_129_392);
    assert_eq!(count("hrnetv2w48-os4-upsampling", 24), 65_862_984);
    // The torchvision stem: 9,536 parameters instead of the deep stem's 112,832, and layer1's
    // first block reads 64 channels instead of 128.
    assert_eq!(
        count("resnet50-os8-deeplabv3", 24) - count("resnet50tv-os8-deeplabv3", 24),
        112_832 - 9_536 + 4_096 + 16_384
    );
}

#[test]
fn output_strides_and_odd_sizes() {
    let device = Device::flex();
    for name in memseg_models::registry::all_names() {
        let (spec, _) = lookup(&name).unwrap();
        let model = Segmentor::new(spec, &BuildOptions::new(5), &device);
        for (h, w) in [(64, 64), (49, 67), (97, 131)] {
            let x = Tensor::<4>::random([1, 3, h, w], Distribution::Normal(0.0, 1.0), &device);
            let (_, features) = model.encoder.forward(x.clone(), &Group::solo());
            // The cost model derives the same feature size as the forward pass.
            let cost = model.cost([h, w]);
            let enc = cost
                .layers
                .iter()
                .rev()
                .find(|l| l.path.starts_with("encoder"))
                .unwrap();
            assert_eq!(
                enc.output[2..],
                features.dims()[2..],
                "{name} at {h}x{w}: cost model feature size"
            );
            let y = model.forward(x);
            assert_eq!(y.dims(), [1, 5, h, w], "{name} at {h}x{w}");
        }
    }
}

#[test]
fn full_size_forward_at_550_by_688() {
    let device = Device::flex();
    let (spec, _) = lookup("mobilenetv2-os16-upsampling-mem").unwrap();
    let model = Segmentor::new(spec, &BuildOptions::new(24), &device);
    let x = Tensor::<4>::random([1, 3, 550, 688], Distribution::Normal(0.0, 1.0), &device);
    assert_eq!(model.forward(x).dims(), [1, 24, 550, 688]);
}

#[test]
fn unknown_model_lists_known_names() {
    let err = lookup("resnet19-os16-upsampling").unwrap_err();
    assert!(err.contains("resnet18-os16-upsampling"), "{err}");
    // A unique output stride may be left out; an ambiguous one must be named.
    assert_eq!(
        lookup("hrnetv2w48-upsampling-mem").unwrap().0.to_string(),
        "hrnetv2w48-os4-upsampling-mem"
    );
    let err = lookup("resnet18-deeplabv3").unwrap_err();
    assert!(
        err.contains("resnet18-os8-deeplabv3") && err.contains("resnet18-os16-deeplabv3"),
        "{err}"
    );
}

#[test]
fn multiply_accumulates_match_the_official_code() {
    // docs/reference-facts.md, "Cost figures of the official code": ptflops on the official
    // classes at 3 x 688 x 512 (H x W), without memory, counting what those classes run (their
    // DeepLabv3 class computes the aux head in eval mode too). DANet's official figure is 23.87
    // (the paper's 25.61 does not reproduce from it); MobileNetV2, whose official figure (8.17)
    // matches no count of this network, is tested separately below. With memory, the official
    // DANet class also runs its aux head at inference (24.72): counted in the official scope.
    let device = Device::flex();
    for (name, official, official_with_memory) in [
        ("resnet18-os16-upsampling", 23.94, 23.97),
        ("resnet18-os16-pspnet", 28.01, 28.04),
        ("resnet18-os16-deeplabv3", 28.64, 28.67),
        ("resnet18-os16-danet", 23.87, 24.72),
        ("resnet18-os8-deeplabv3", 93.44, 93.57),
        ("resnet50-os8-deeplabv3", 243.17, 243.71),
    ] {
        let (spec, _) = lookup(name).unwrap();
        let model = Segmentor::new(spec, &BuildOptions::new(24), &device);
        let ours = model.cost_in([688, 512], CostScope::Official).total() as f64 / 1e9;
        let rel = (ours - official) / official;
        eprintln!("{name}: {ours:.3} GMAC vs official {official} ({:+.2}%)", 100.0 * rel);
        assert!(rel.abs() < 0.03, "{name}: {ours:.3} vs {official}");
        let (spec, _) = lookup(&format!("{name}-mem")).unwrap();
        let with_model = Segmentor::new(spec, &BuildOptions::new(24), &device);
        let ours_with = with_model.cost_in([688, 512], CostScope::Official).total() as f64 / 1e9;
        let rel_with = (ours_with - official_with_memory) / official_with_memory;
        eprintln!(
            "{name}-mem: {ours_with:.3} GMAC vs official {official_with_memory} ({:+.2}%)",
            100.0 * rel_with
        );
        assert!(
            rel_with.abs() < 0.03,
            "{name}-mem: {ours_with:.3} vs {official_with_memory}"
        );
        // What the memory adds in the official scope is the memory alone, except for DANet,
        // whose class with memory also runs the aux head.
        let added = ours_with - ours;
        let official_added = official_with_memory - official;
        assert!(
            (added - official_added).abs() < 0.05 + 0.1 * official_added,
            "{name}: memory adds {added:.3} against the official {official_added:.2}"
        );
        let with = with_model.cost([688, 512]);
        // The paper's convention for the memory: one N x D x K similarity product.
        let d = if name.starts_with("resnet50") { 2048 } else { 512 };
        let os = spec.output_stride;
        assert_eq!(
            with.memory_similarity,
            (688usize.div_ceil(os) * 512usize.div_ceil(os) * d * 24) as u64
        );
        assert!(with.total() > model.cost([688, 512]).total());
    }
}

#[test]
fn hrnet_multiply_accumulates_match_at_550_by_688() {
    // HRNet's paper figure (137.48) reproduces from the official code at 550 x 688 (137.76), not at
    // the 688 x 512 of the other rows (126.80).
    let device = Device::flex();
    let (spec, _) = lookup("hrnetv2w48-os4-upsampling").unwrap();
    let model = Segmentor::new(spec, &BuildOptions::new(24), &device);
    for (hw, official) in [([550, 688], 137.76), ([688, 512], 126.80)] {
        let ours = model.cost(hw).total() as f64 / 1e9;
        eprintln!("hrnet at {hw:?}: {ours:.3} vs official {official}");
        assert!(((ours - official) / official).abs() < 0.03, "{ours} vs {official}");
    }
}

#[test]
fn mobilenetv2_counts_against_paper_and_official_code() {
    // The paper prints 4.65; the official code measures 8.17. memseg's count of the network the
    // paper describes (aux head included, as the official DeepLabv3 class runs it) is within 3% of
    // the paper's figure and far from the code's; docs/models.md says so.
    let (spec, _) = lookup("mobilenetv2-os16-upsampling").unwrap();
    let model = Segmentor::new(spec, &BuildOptions::new(24), &Device::flex());
    let ours = model.cost_in([688, 512], CostScope::Official).total() as f64 / 1e9;
    eprintln!("mobilenetv2: {ours:.3} vs paper 4.65, official code 8.17");
    assert!(((ours - 4.65) / 4.65).abs() < 0.03);
    assert!(ours < 0.6 * 8.17);
}
