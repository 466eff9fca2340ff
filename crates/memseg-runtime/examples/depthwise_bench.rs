//! Times the runtime's depthwise 3x3 convolution alone on MobileNetV2's shapes at 688x512 (OS
//! 16), in f32 and in int8: `cargo run --release -p memseg-runtime --example depthwise_bench`
//! (`MEMSEG_F32_ISA`, `MEMSEG_INT8_ISA`: as for the CLI). Each line gives the median of 200
//! calls and the multiply rate; the int8 calls take f32 in and out, so they include the
//! input's quantisation.

use memseg_runtime::Feat;
use memseg_runtime::conv::{Act, Conv, WinogradPolicy};
use std::time::Instant;

fn main() {
    // As the compiled model does: freed buffers stay in the heap, so outputs do not page-fault.
    memseg_nn::alloc::keep_freed_memory();
    memseg_runtime::quant::Isa::choose_paths_from_env().expect("the kernel paths");
    // (height, width, channels, dilation): the 1/16 map's widest layers at both dilations, the
    // 1/4 and 1/2 maps' (which the fused blocks run in windows of rows).
    for &(h, w, c, d) in &[
        (32usize, 43usize, 960usize, 2usize),
        (32, 43, 480, 1),
        (128, 172, 144, 1),
        (256, 344, 96, 1),
    ] {
        let weights: Vec<f32> = (0..c * 9).map(|i| ((i * 7 % 13) as f32 - 6.0) / 30.0).collect();
        let conv = Conv::new(
            &weights,
            None,
            (c, c, 3),
            c,
            1,
            d,
            d,
            None,
            Act::Relu6,
            WinogradPolicy::Off,
        );
        let x = Feat::new(
            1,
            h,
            w,
            c,
            (0..h * w * c).map(|i| ((i * 11 % 17) as f32 - 8.0) / 5.0).collect(),
        );
        let mut int8 = conv.clone();
        int8.quantize(memseg_runtime::quant::ActQuant::from_range(-1.6, 1.6), false);
        for (kind, conv) in [("f32", &conv), ("int8", &int8)] {
            let mut times: Vec<f64> = (0..200)
                .map(|_| {
                    let t = Instant::now();
                    let y = std::hint::black_box(conv.forward(&x));
                    let ms = t.elapsed().as_secs_f64() * 1e3;
                    drop(y);
                    ms
                })
                .collect();
            times.sort_by(f64::total_cmp);
            let macs = (h * w * c * 9) as f64;
            println!(
                "{h}x{w}x{c} d{d} {kind}: median {:.3} ms ({:.0} GMAC/s, {} threads)",
                times[100],
                macs / times[100] / 1e6,
                rayon::current_num_threads()
            );
        }
    }
}
