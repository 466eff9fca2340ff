//! MPI, opened at run time.
//!
//! The library is loaded with `dlopen` rather than linked, so one memseg binary runs with or
//! without MPI installed and builds with no MPI headers. Two ABIs exist: Open MPI's, where
//! handles are addresses of predefined objects (`&ompi_mpi_comm_world`), and the MPICH ABI
//! (MPICH, Intel MPI, Cray MPICH), where they are fixed integers. Only the calls training
//! needs are bound: init, rank, size, allreduce of doubles, finalize.

use crate::Collective;
use libloading::os::unix::{Library, RTLD_GLOBAL, RTLD_NOW, Symbol};
use std::ffi::{c_int, c_void};

/// Why MPI could not be used.
#[derive(Debug, thiserror::Error)]
pub enum MpiError {
    #[error(
        "cannot load an MPI library (tried {tried}): {last}; install Open MPI (Debian: openmpi-bin) or set MEMSEG_MPI_LIB"
    )]
    Load { tried: String, last: String },
    #[error("{library}: missing symbol {symbol}: {source}")]
    Symbol {
        library: String,
        symbol: &'static str,
        source: libloading::Error,
    },
    #[error("{call} returned MPI error code {code}")]
    Call { call: &'static str, code: c_int },
}

/// Environment variables set by launchers, with the world size they hold.
const SIZE_VARIABLES: [&str; 4] = ["OMPI_COMM_WORLD_SIZE", "PMI_SIZE", "PMIX_SIZE", "MPI_LOCALNRANKS"];

/// The world size a launcher (`mpirun`, `mpiexec`, `srun --mpi=pmix`) announced, if any.
pub fn launched_size() -> Option<usize> {
    SIZE_VARIABLES
        .iter()
        .find_map(|v| std::env::var(v).ok()?.trim().parse().ok())
}

/// The process's rank on its own node, from the launcher (to pick `cuda:<local rank>`).
pub fn local_rank() -> Option<usize> {
    [
        "OMPI_COMM_WORLD_LOCAL_RANK",
        "MPI_LOCALRANKID",
        "SLURM_LOCALID",
        "PMI_LOCAL_RANK",
    ]
    .iter()
    .find_map(|v| std::env::var(v).ok()?.trim().parse().ok())
}

type Init = unsafe extern "C" fn(*mut c_int, *mut *mut *mut i8) -> c_int;
type Finalize = unsafe extern "C" fn() -> c_int;

enum Abi {
    /// Handles are pointers to the library's predefined objects.
    OpenMpi {
        comm_world: *mut c_void,
        double: *mut c_void,
        sum: *mut c_void,
        rank: Symbol<unsafe extern "C" fn(*mut c_void, *mut c_int) -> c_int>,
        size: Symbol<unsafe extern "C" fn(*mut c_void, *mut c_int) -> c_int>,
        allreduce: Symbol<
            unsafe extern "C" fn(*const c_void, *mut c_void, c_int, *mut c_void, *mut c_void, *mut c_void) -> c_int,
        >,
    },
    /// Handles are the MPICH ABI's integer constants.
    Mpich {
        rank: Symbol<unsafe extern "C" fn(c_int, *mut c_int) -> c_int>,
        size: Symbol<unsafe extern "C" fn(c_int, *mut c_int) -> c_int>,
        allreduce: Symbol<unsafe extern "C" fn(*const c_void, *mut c_void, c_int, c_int, c_int, c_int) -> c_int>,
    },
}

const MPICH_COMM_WORLD: c_int = 0x4400_0000;
const MPICH_DOUBLE: c_int = 0x4c00_080b;
const MPICH_SUM: c_int = 0x5800_0003;

/// MPI_COMM_WORLD of this process. Finalizes MPI when dropped (or at [`MpiWorld::finalize`]).
pub struct MpiWorld {
    abi: Abi,
    finalize: Symbol<Finalize>,
    rank: usize,
    world: usize,
    finalized: bool,
    /// Held across each MPI call: the library is initialised with `MPI_Init` (no thread
    /// support asked for), so calls must never overlap.
    calls: std::sync::Mutex<()>,
    // Kept last: the symbols above point into it.
    _library: Library,
}

// SAFETY: the raw handles are addresses of the MPI library's predefined objects, immutable and
// valid while `_library` is loaded, which the struct owns. Every MPI call takes `calls` first,
// so no two overlap. Training issues them from the rank's thread, the one that called
// `MPI_Init` (Burn runs a backward pass, and the reductions recorded in it, on the calling
// thread).
unsafe impl Send for MpiWorld {}
// SAFETY: as for Send: shared access only reaches MPI through the `calls` lock.
unsafe impl Sync for MpiWorld {}

fn symbol<T>(lib: &Library, name: &'static str, library: &str) -> Result<Symbol<T>, MpiError> {
    let mut bytes = name.as_bytes().to_vec();
    bytes.push(0);
    // SAFETY: the type T is the C signature (or data type) of the named MPI symbol.
    unsafe { lib.get::<T>(&bytes) }.map_err(|source| MpiError::Symbol {
        library: library.to_string(),
        symbol: name,
        source,
    })
}

fn check(call: &'static str, code: c_int) -> Result<(), MpiError> {
    if code == 0 {
        Ok(())
    } else {
        Err(MpiError::Call { call, code })
    }
}

impl MpiWorld {
    /// Loads MPI (`MEMSEG_MPI_LIB`, else Open MPI's `libmpi.so.40`, else MPICH's
    /// `libmpi.so.12`), calls `MPI_Init` and reads this process's rank and the world size.
    pub fn init() -> Result<Self, MpiError> {
        let candidates: Vec<String> = match std::env::var("MEMSEG_MPI_LIB") {
            Ok(p) => vec![p],
            Err(_) => ["libmpi.so.40", "libmpi.so.12", "libmpi.so"].map(String::from).to_vec(),
        };
        let mut last = String::new();
        let mut opened = None;
        for name in &candidates {
            // RTLD_GLOBAL: Open MPI's plugins resolve symbols of libmpi itself.
            // SAFETY: loading a shared library runs its constructors; MPI libraries are safe to load.
            match unsafe { Library::open(Some(name), RTLD_NOW | RTLD_GLOBAL) } {
                Ok(lib) => {
                    opened = Some((lib, name.clone()));
                    break;
                }
                Err(e) => last = e.to_string(),
            }
        }
        let Some((lib, name)) = opened else {
            return Err(MpiError::Load {
                tried: candidates.join(", "),
                last,
            });
        };
        let init: Symbol<Init> = symbol(&lib, "MPI_Init", &name)?;
        let finalize: Symbol<Finalize> = symbol(&lib, "MPI_Finalize", &name)?;
        let is_open_mpi = symbol::<*mut c_void>(&lib, "ompi_mpi_comm_world", &name).is_ok();
        let abi = if is_open_mpi {
            let data = |s: &'static str| -> Result<*mut c_void, MpiError> {
                // The symbol's address is the handle.
                Ok(*symbol::<*mut c_void>(&lib, s, &name)?)
            };
            Abi::OpenMpi {
                comm_world: data("ompi_mpi_comm_world")?,
                double: data("ompi_mpi_double")?,
                sum: data("ompi_mpi_op_sum")?,
                rank: symbol(&lib, "MPI_Comm_rank", &name)?,
                size: symbol(&lib, "MPI_Comm_size", &name)?,
                allreduce: symbol(&lib, "MPI_Allreduce", &name)?,
            }
        } else {
            Abi::Mpich {
                rank: symbol(&lib, "MPI_Comm_rank", &name)?,
                size: symbol(&lib, "MPI_Comm_size", &name)?,
                allreduce: symbol(&lib, "MPI_Allreduce", &name)?,
            }
        };
        // SAFETY: MPI_Init accepts null argc/argv.
        check("MPI_Init", unsafe { init(std::ptr::null_mut(), std::ptr::null_mut()) })?;
        let (mut rank, mut size) = (0 as c_int, 0 as c_int);
        // SAFETY: valid communicator handles and out-pointers.
        unsafe {
            match &abi {
                Abi::OpenMpi {
                    comm_world,
                    rank: r,
                    size: s,
                    ..
                } => {
                    check("MPI_Comm_rank", r(*comm_world, &mut rank))?;
                    check("MPI_Comm_size", s(*comm_world, &mut size))?;
                }
                Abi::Mpich { rank: r, size: s, .. } => {
                    check("MPI_Comm_rank", r(MPICH_COMM_WORLD, &mut rank))?;
                    check("MPI_Comm_size", s(MPICH_COMM_WORLD, &mut size))?;
                }
            }
        }
        Ok(Self {
            abi,
            finalize,
            rank: rank as usize,
            world: size as usize,
            finalized: false,
            calls: std::sync::Mutex::new(()),
            _library: lib,
        })
    }

    /// Calls `MPI_Finalize` (once); later reductions are errors.
    pub fn finalize(&mut self) {
        if !self.finalized {
            self.finalized = true;
            // SAFETY: MPI was initialised by `init` and is finalised once.
            unsafe { (self.finalize)() };
        }
    }
}

impl Drop for MpiWorld {
    fn drop(&mut self) {
        self.finalize();
    }
}

impl Collective for MpiWorld {
    fn rank(&self) -> usize {
        self.rank
    }

    fn world(&self) -> usize {
        self.world
    }

    fn all_reduce_sum(&self, buf: &mut [f64]) {
        assert!(!self.finalized, "MPI reduction after MPI_Finalize");
        let _serialised = self.calls.lock().unwrap_or_else(|e| e.into_inner());
        // MPI counts are C ints: reduce in pieces that fit.
        for chunk in buf.chunks_mut(1 << 30) {
            let n = chunk.len() as c_int;
            let out = chunk.as_mut_ptr() as *mut c_void;
            // MPI_IN_PLACE is not used; a separate send copy keeps the call simple.
            let send = chunk.to_vec();
            // SAFETY: both buffers hold `n` doubles and outlive the call; the handles and the
            // function were loaded from the MPI library this world was initialised with.
            let code = unsafe {
                match &self.abi {
                    Abi::OpenMpi {
                        comm_world,
                        double,
                        sum,
                        allreduce,
                        ..
                    } => allreduce(send.as_ptr() as *const c_void, out, n, *double, *sum, *comm_world),
                    Abi::Mpich { allreduce, .. } => allreduce(
                        send.as_ptr() as *const c_void,
                        out,
                        n,
                        MPICH_DOUBLE,
                        MPICH_SUM,
                        MPICH_COMM_WORLD,
                    ),
                }
            };
            // MPI's default error handler aborts the job before returning an error; a code
            // here means a handler was changed, and results would be wrong: stop.
            assert_eq!(code, 0, "MPI_Allreduce failed with code {code}");
        }
    }
}
