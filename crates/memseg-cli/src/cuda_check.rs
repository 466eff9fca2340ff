//! What a GPU machine must have for `--device cuda:N`, checked before Burn's CUDA backend
//! starts: the NVIDIA driver library (`libcuda.so.1`), a device numbered N, and NVRTC
//! (`libnvrtc.so*`), with which memseg's build compiles its kernels at run time.

use std::ffi::{CStr, CString, c_int, c_void};

/// Library names searched, in this order (those cudarc also tries).
const DRIVER: &[&str] = &["libcuda.so.1", "libcuda.so"];
const NVRTC: &[&str] = &["libnvrtc.so", "libnvrtc.so.13", "libnvrtc.so.12", "libnvrtc.so.11.2"];

fn open_any(names: &[&'static str]) -> Option<(*mut c_void, &'static str)> {
    names.iter().find_map(|&name| {
        let c = CString::new(name).expect("no NUL in a library name");
        // SAFETY: dlopen with a valid C string; the handle is kept for the process's life
        // (Burn's backend opens the same libraries again).
        let handle = unsafe { libc::dlopen(c.as_ptr(), libc::RTLD_NOW | libc::RTLD_GLOBAL) };
        (!handle.is_null()).then_some((handle, name))
    })
}

fn symbol(handle: *mut c_void, name: &CStr) -> Option<*mut c_void> {
    // SAFETY: a handle returned by dlopen and a valid C string.
    let f = unsafe { libc::dlsym(handle, name.as_ptr()) };
    (!f.is_null()).then_some(f)
}

/// The driver version and device count, or what is missing, for GPU `index`.
pub fn preflight(index: usize) -> Result<String, String> {
    let Some((driver, driver_name)) = open_any(DRIVER) else {
        return Err(format!(
            "the NVIDIA driver library was not found (searched {}); install the NVIDIA driver, or in a container run with the NVIDIA container runtime",
            DRIVER.join(", ")
        ));
    };
    type CuInit = unsafe extern "C" fn(u32) -> c_int;
    type CuInt = unsafe extern "C" fn(*mut c_int) -> c_int;
    let missing = |what: &str| format!("{driver_name} lacks {what}: not an NVIDIA driver library");
    let init = symbol(driver, c"cuInit").ok_or_else(|| missing("cuInit"))?;
    let version = symbol(driver, c"cuDriverGetVersion").ok_or_else(|| missing("cuDriverGetVersion"))?;
    let count = symbol(driver, c"cuDeviceGetCount").ok_or_else(|| missing("cuDeviceGetCount"))?;
    // SAFETY: the driver API's own signatures: cuInit(unsigned), cuDriverGetVersion(int*),
    // cuDeviceGetCount(int*), each returning a CUresult.
    let (status, driver_version, devices) = unsafe {
        let init: CuInit = std::mem::transmute(init);
        let version: CuInt = std::mem::transmute(version);
        let count: CuInt = std::mem::transmute(count);
        let status = init(0);
        let (mut v, mut n) = (0, 0);
        if status == 0 {
            version(&mut v);
            count(&mut n);
        }
        (status, v, n)
    };
    if status != 0 {
        return Err(format!(
            "{driver_name} loaded, but cuInit failed with CUDA error {status} (100: no device; 999: driver and kernel module disagree)"
        ));
    }
    let version = format!("CUDA driver {}.{}", driver_version / 1000, (driver_version % 1000) / 10);
    if index >= devices as usize {
        return Err(format!(
            "{version}: GPU {index} requested, {devices} visible (CUDA_VISIBLE_DEVICES?)"
        ));
    }
    if open_any(NVRTC).is_none() {
        return Err(format!(
            "{version}, {devices} GPU(s), but NVRTC was not found (searched {}); memseg compiles its GPU kernels with it at run time: install the CUDA toolkit's NVRTC or `pip install nvidia-cuda-nvrtc-cu12`, and put its lib directory on LD_LIBRARY_PATH",
            NVRTC.join(", ")
        ));
    }
    Ok(format!("{version}, {devices} GPU(s), NVRTC found"))
}

#[cfg(test)]
mod tests {
    #[test]
    fn a_machine_without_a_driver_gets_one_line_naming_it() {
        // This machine and CI have no NVIDIA driver: the answer names what is missing.
        if super::open_any(super::DRIVER).is_none() {
            let e = super::preflight(0).unwrap_err();
            assert!(e.contains("NVIDIA driver library was not found"), "{e}");
            assert!(!e.contains('\n'), "{e}");
        }
    }
}
