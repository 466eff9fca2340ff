//! Times the memory module's training forward and backward alone (read, triplet and compactness
//! losses, write, and the gradients of G, both losses and gamma) on the features of the two
//! benchmark networks' training steps, batch 8: ResNet18-DeepLabv3 at 512 x 512 (512 x 32 x 32
//! features) and MobileNetV2-Upsampling at 256 x 256 (320 x 16 x 16), 24 items, the official
//! options. The fused operations and Burn's composed ones alternate in rounds; each line gives
//! both medians and their ratio.
//!
//! `cargo run --release -p memseg-nn --example memory_train_bench [ROUNDS] [fused|composed]`
//! (a path named: that path alone, for a profiler). `MEMSEG_F32_ISA` caps the float loops as for
//! the CLI (`avx2`, `baseline`).

use burn::tensor::{Device, Tensor, TensorData};
use memseg_nn::dist::Group;
use memseg_nn::memory::{Memory, MemoryOptions};
use std::time::Instant;

/// One forward and backward; milliseconds.
fn step(memory: &Memory, x: &[f32], dims: [usize; 4], r: &Tensor<4>, composed: bool) -> f64 {
    let device = r.device();
    let f = Tensor::<4>::from_data(TensorData::new(x.to_vec(), dims), &device).require_grad();
    let t = Instant::now();
    let out = if composed {
        memory.forward_train_composed(f.clone(), &Group::solo())
    } else {
        memory.forward_train(f.clone(), &Group::solo())
    };
    let total = (out.features * r.clone()).sum() + out.triplet.mul_scalar(0.05) + out.compact;
    let grads = total.backward();
    let g = f.grad(&grads).expect("feature gradient");
    let _ = std::hint::black_box((g.into_data(), out.new_items.into_data()));
    t.elapsed().as_secs_f64() * 1e3
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn main() {
    memseg_nn::alloc::keep_freed_memory();
    memseg_nn::simd::choose_from_env("MEMSEG_F32_ISA", memseg_nn::simd::FloatIsa::choose).expect("the float path");
    let rounds: usize = std::env::args().nth(1).map_or(7, |a| a.parse().expect("ROUNDS"));
    let only = std::env::args().nth(2);
    let paths: Vec<bool> = match only.as_deref() {
        None => vec![false, true],
        Some("fused") => vec![false],
        Some("composed") => vec![true],
        Some(other) => panic!("unknown path {other:?} (fused or composed)"),
    };
    let device = Device::flex().autodiff();
    for (name, dims) in [
        ("resnet18-deeplabv3 512x512", [8usize, 512, 32, 32]),
        ("mobilenetv2-upsampling 256x256", [8, 320, 16, 16]),
    ] {
        let n: usize = dims.iter().product();
        let x: Vec<f32> = (0..n).map(|i| (0.37 * i as f32).sin().max(0.0)).collect();
        let r = Tensor::<4>::from_data(
            TensorData::new(
                (0..n).map(|i| (0.13 * i as f32).cos() * 1e-3).collect::<Vec<f32>>(),
                dims,
            ),
            &device,
        );
        let memory = Memory::new(24, dims[1], MemoryOptions::official(), 1, &device);
        for &composed in &paths {
            step(&memory, &x, dims, &r, composed);
        }
        if paths.len() == 1 {
            let times: Vec<f64> = (0..rounds).map(|_| step(&memory, &x, dims, &r, paths[0])).collect();
            println!(
                "{name}: {} {:.1} ms",
                only.as_deref().unwrap_or_default(),
                median(times)
            );
            continue;
        }
        let (mut fused, mut burn, mut ratios) = (Vec::new(), Vec::new(), Vec::new());
        for round in 0..rounds {
            let mut times = [0.0; 2];
            for k in 0..2 {
                let composed = (k + round) % 2 == 1;
                times[usize::from(composed)] = step(&memory, &x, dims, &r, composed);
            }
            fused.push(times[0]);
            burn.push(times[1]);
            ratios.push(times[0] / times[1]);
        }
        println!(
            "{name}: fused {:.1} ms, Burn's operations {:.1} ms, fused / Burn median {:.2}x ({rounds} rounds, {} threads)",
            median(fused),
            median(burn),
            median(ratios),
            rayon::current_num_threads()
        );
    }
}
