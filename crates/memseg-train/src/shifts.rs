//! Controlled illumination shifts for the robustness evaluation (the paper's claim is that the
//! memory helps under changing light). The pixel math lives in `memseg_data::photometric`, which
//! the optional photometric training augmentation shares.

pub use memseg_data::photometric::ShiftKind;
