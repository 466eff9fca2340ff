//! `mpirun -np 2 target/debug/examples/mpi_sum`: each rank prints the sum and maximum of
//! rank-dependent values (a smoke check of the MPI binding).
use memseg_dist::Collective;

fn main() {
    let world = memseg_dist::mpi::MpiWorld::init().unwrap_or_else(|e| {
        eprintln!("{e}");
        std::process::exit(1)
    });
    let r = world.rank() as f64;
    let mut s = [r + 1.0, 0.5];
    world.all_reduce_sum(&mut s);
    let mut m = [r, -r];
    world.all_reduce_max(&mut m);
    println!("rank {} of {}: sum {s:?} max {m:?}", world.rank(), world.world());
}
