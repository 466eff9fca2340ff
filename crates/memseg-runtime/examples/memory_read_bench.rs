//! Times the runtime's memory read alone at a network's feature size (default: MobileNetV2 at
//! 688x512, OS 16: 43x32 pixels, 320 channels, 24 items), in f32 and in int8 (the int8
//! networks' read): `cargo run --release -p memseg-runtime --example memory_read_bench [H W D K]`
//! (`MEMSEG_F32_ISA`, `MEMSEG_INT8_ISA`: as for the CLI).

use memseg_runtime::Feat;
use memseg_runtime::memory_read::MemoryRead;
use std::time::Instant;

fn main() {
    // As the compiled model does: freed buffers stay in the heap instead of going back to the
    // kernel, so a forward's allocations do not page-fault.
    memseg_nn::alloc::keep_freed_memory();
    // The CLI's path choices, so that the narrower paths can be timed here too.
    memseg_runtime::quant::Isa::choose_paths_from_env().expect("the kernel paths");
    let a: Vec<usize> = std::env::args().skip(1).map(|s| s.parse().expect("a number")).collect();
    let (h, w, d, k) = match a.as_slice() {
        [h, w, d, k] => (*h, *w, *d, *k),
        _ => (32, 43, 320, 24),
    };
    let mut s = 1u32;
    let mut rnd = || {
        s = s.wrapping_mul(1664525).wrapping_add(1013904223);
        (s >> 8) as f32 / (1 << 24) as f32 - 0.5
    };
    let mut items: Vec<f32> = (0..k * d).map(|_| rnd()).collect();
    for row in items.chunks_mut(d) {
        let n = row.iter().map(|v| v * v).sum::<f32>().sqrt();
        row.iter_mut().for_each(|v| *v /= n);
    }
    let f = Feat {
        n: 1,
        h,
        w,
        c: d,
        data: (0..h * w * d).map(|_| rnd()).collect(),
    };
    for (normalize_query, int8) in [(true, false), (false, false), (true, true), (false, true)] {
        let mut m = MemoryRead::new(items.clone(), k, d, 0.1, normalize_query);
        if int8 {
            m.quantize();
        }
        let mut times = Vec::new();
        // The read works in place: each forward takes the previous one's output.
        let mut x = f.clone();
        for _ in 0..400 {
            let t = Instant::now();
            x = std::hint::black_box(m.forward(x));
            times.push(t.elapsed().as_secs_f64() * 1e3);
        }
        times.sort_by(f64::total_cmp);
        println!(
            "{h}x{w}x{d}, {k} items, normalize_query {normalize_query}, {}: median {:.3} ms, p10 {:.3}, p90 {:.3} ({} threads)",
            if int8 { "int8" } else { "f32" },
            times[200],
            times[40],
            times[360],
            rayon::current_num_threads()
        );
    }
}
