//! Per-tensor agreement, the way the golden tests state it: ||ours - ref|| / ||ref||, with the
//! largest absolute difference reported beside it.

/// Relative L2 error and max absolute difference of `ours` against `reference`.
#[derive(Debug, Clone, Copy)]
pub struct Agreement {
    pub relative: f64,
    pub max_abs: f64,
}

pub fn agreement(ours: &[f32], reference: &[f64]) -> Agreement {
    agreement_f64(&ours.iter().map(|&v| v as f64).collect::<Vec<_>>(), reference)
}

/// [`agreement`] of a float64 computation.
pub fn agreement_f64(ours: &[f64], reference: &[f64]) -> Agreement {
    assert_eq!(ours.len(), reference.len(), "tensor lengths differ");
    let mut diff2 = 0.0f64;
    let mut ref2 = 0.0f64;
    let mut max_abs = 0.0f64;
    for (&o, &r) in ours.iter().zip(reference) {
        let d = o - r;
        diff2 += d * d;
        ref2 += r * r;
        max_abs = max_abs.max(d.abs());
    }
    let relative = if ref2 > 0.0 {
        (diff2 / ref2).sqrt()
    } else {
        diff2.sqrt()
    };
    Agreement { relative, max_abs }
}

/// Panics with the name, the relative error and the max abs difference when above `tol`.
pub fn assert_close(name: &str, ours: &[f32], reference: &[f64], tol: f64) -> Agreement {
    let a = agreement(ours, reference);
    eprintln!("{name}: relative {:.3e}, max abs {:.3e}", a.relative, a.max_abs);
    assert!(
        a.relative <= tol && a.relative.is_finite(),
        "{name}: relative error {:.3e} > {tol:.1e} (max abs {:.3e})",
        a.relative,
        a.max_abs
    );
    a
}
