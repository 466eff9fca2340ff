//! Run-time instruction-set dispatch for the runtime's own loops: memseg-nn's
//! [`multiversion!`](memseg_nn::multiversion), which compiles one body for AVX-512, AVX2+FMA and
//! the baseline and picks the widest the CPU has at each call.

pub(crate) use memseg_nn::multiversion;
