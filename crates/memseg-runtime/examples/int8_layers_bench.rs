//! Times a registry network's int8 engine with the layers this CPU's int8 path pays for
//! (`Int8Layers::Paying`, what `--engine int8` runs) against every calibrated layer in int8
//! (`Int8Layers::Calibrated`, what the QDQ export holds), in alternating rounds, to check the
//! per-path choices (`Isa::thin_blocks_pay`, `Isa::int8_beats_winograd_f4`):
//! `cargo run --release -p memseg-runtime --example int8_layers_bench [MODEL [ROUNDS [H W]]]`
//! (default mobilenetv2-os16-upsampling, 9 rounds of 5 forwards, 512 x 688; `MEMSEG_F32_ISA`,
//! `MEMSEG_INT8_ISA`: as for the CLI).

use burn::module::Module;
use burn::tensor::{Device, Distribution, Tensor};
use memseg_models::registry::lookup;
use memseg_models::{BuildOptions, Segmentor};
use memseg_runtime::conv::WinogradPolicy;
use memseg_runtime::{FastModel, Feat, Int8Layers};
use std::time::Instant;

fn main() {
    // As the compiled model does: freed buffers stay in the heap, so outputs do not page-fault.
    memseg_nn::alloc::keep_freed_memory();
    // The CLI's path choices, so that the narrower paths can be timed here too.
    memseg_runtime::quant::Isa::choose_paths_from_env().expect("the kernel paths");
    let args: Vec<String> = std::env::args().skip(1).collect();
    let name = args.first().map_or("mobilenetv2-os16-upsampling", String::as_str);
    let number = |i: usize, default: usize| args.get(i).map_or(default, |s| s.parse().expect("a number"));
    let (rounds, h, w) = (number(1, 9), number(2, 512), number(3, 688));
    const ITERS: usize = 5;

    let device = Device::flex();
    let (spec, _) = lookup(name).expect("a registry network");
    let model = Segmentor::new(spec, &BuildOptions::new(24), &device).valid();
    let input = Tensor::<4>::random([1, 3, h, w], Distribution::Normal(0.0, 1.0), &device);
    let pixels = input
        .into_data()
        .convert::<f32>()
        .try_to_vec::<f32>()
        .expect("f32 input");
    let x = Feat::from_nchw(1, 3, h, w, &pixels);
    let calibration = FastModel::compile_with(&model, WinogradPolicy::Off).calibrate([&x]);
    let engines = [Int8Layers::Paying, Int8Layers::Calibrated]
        .map(|layers| FastModel::compile_int8_to(&model, &calibration, WinogradPolicy::Auto, layers).unwrap());
    for e in &engines {
        std::hint::black_box(e.predict(&x));
    }
    let median = |mut v: Vec<f64>| {
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    };
    let mut ratios = Vec::new();
    let mut medians = [Vec::new(), Vec::new()];
    for round in 0..rounds {
        let mut round_ms = [0.0; 2];
        let order = if round % 2 == 0 { [0, 1] } else { [1, 0] };
        for i in order {
            let times = (0..ITERS)
                .map(|_| {
                    let t = Instant::now();
                    std::hint::black_box(engines[i].predict(&x));
                    t.elapsed().as_secs_f64() * 1e3
                })
                .collect();
            round_ms[i] = median(times);
            medians[i].push(round_ms[i]);
        }
        println!(
            "round {round}: paying {:.1} ms, calibrated {:.1} ms",
            round_ms[0], round_ms[1]
        );
        ratios.push(round_ms[1] / round_ms[0]);
    }
    let (lo, hi) = ratios
        .iter()
        .fold((f64::MAX, f64::MIN), |(l, h), &r| (l.min(r), h.max(r)));
    println!(
        "{name} {h}x{w}, int8 path {}, float path {}: paying {:.1} ms, calibrated {:.1} ms (medians of rounds); calibrated / paying {:.3}x ({lo:.3}-{hi:.3})",
        memseg_runtime::quant::Isa::in_use(),
        memseg_nn::simd::FloatIsa::in_use(),
        median(medians[0].clone()),
        median(medians[1].clone()),
        median(ratios.clone()),
    );
}
