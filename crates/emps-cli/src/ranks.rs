//! Split runs: the ranks of `mpirun -n N emps run CASE` (the `mpi` feature), or `--ranks N`
//! threads of one process. Both run [`run_rank`] on each rank over a [`Comm`]; rank 0 writes
//! every output.

use std::sync::Arc;

use anyhow::Result;
use emps_solver::{Aborted, Comm, LocalComm};

use crate::run::Stopped;

/// Runs `n` ranks of `f` as threads. The first error (rank 0's first) is returned; a rank that
/// fails stops the others.
pub fn run_threads(n: usize, f: impl Fn(Arc<dyn Comm>) -> Result<()> + Sync) -> Result<()> {
    let comms: Vec<Arc<LocalComm>> = LocalComm::ranks(n).into_iter().map(Arc::new).collect();
    let f = &f;
    let results: Vec<Option<Result<()>>> = std::thread::scope(|s| {
        let handles: Vec<_> = comms
            .iter()
            .map(|c| {
                let c = c.clone();
                s.spawn(move || {
                    let comm: Arc<dyn Comm> = c.clone();
                    let r = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| f(comm)));
                    match r {
                        Ok(Err(e)) if e.downcast_ref::<Stopped>().is_none() => {
                            c.abort(1);
                            Some(Err(e))
                        }
                        Ok(r) => Some(r),
                        // Stopped by another rank's error.
                        Err(p) if p.downcast_ref::<Aborted>().is_some() => None,
                        Err(p) => {
                            c.abort(1);
                            std::panic::resume_unwind(p)
                        }
                    }
                })
            })
            .collect();
        handles.into_iter().map(|h| h.join().unwrap_or_else(|p| std::panic::resume_unwind(p))).collect()
    });
    let mut first_ok = None;
    for r in results.into_iter().flatten() {
        match r {
            Err(e) if e.downcast_ref::<Stopped>().is_none() => return Err(e),
            other => {
                first_ok.get_or_insert(other);
            }
        }
    }
    first_ok.unwrap_or(Ok(()))
}

#[cfg(feature = "mpi")]
mod over_mpi {
    use std::sync::{Arc, Mutex};

    use anyhow::Result;
    use emps_solver::Comm;
    use mpi::datatype::{Partition, PartitionMut};
    use mpi::topology::SimpleCommunicator;
    use mpi::traits::*;

    use crate::run::Stopped;

    /// MPI_COMM_WORLD as a [`Comm`]. Only the thread that runs the simulation calls MPI (MPI
    /// is initialised with MPI_THREAD_FUNNELED); the solver's worker threads never do.
    pub struct MpiComm {
        world: SimpleCommunicator,
    }

    // SAFETY: the communicator is used from one thread only (see above); `Comm` asks for
    // Send + Sync because the decomposition is held inside the Simulation that rayon borrows.
    unsafe impl Send for MpiComm {}
    unsafe impl Sync for MpiComm {}

    impl Comm for MpiComm {
        fn rank(&self) -> usize {
            self.world.rank() as usize
        }

        fn size(&self) -> usize {
            self.world.size() as usize
        }

        fn all_to_all(&self, send: Vec<Vec<u8>>) -> Vec<Vec<u8>> {
            let counts: Vec<i32> = send.iter().map(|b| i32::try_from(b.len()).expect("an exchange of over 2 GiB to one rank")).collect();
            let mut recv_counts = vec![0i32; counts.len()];
            self.world.all_to_all_into(&counts[..], &mut recv_counts[..]);
            let displs = |c: &[i32]| c.iter().scan(0i32, |acc, &x| Some(std::mem::replace(acc, *acc + x))).collect::<Vec<i32>>();
            let (send_displs, recv_displs) = (displs(&counts), displs(&recv_counts));
            // Both buffers on the heap (at least a byte each): empty vectors share a dangling
            // address, which Open MPI takes for an in-place exchange and refuses.
            let mut flat: Vec<u8> = Vec::with_capacity(send.iter().map(Vec::len).sum::<usize>().max(1));
            for b in &send {
                flat.extend_from_slice(b);
            }
            let total: usize = recv_counts.iter().map(|&c| c as usize).sum();
            let mut got = vec![0u8; total.max(1)];
            {
                let partition = Partition::new(&flat[..], &counts[..], &send_displs[..]);
                let mut into = PartitionMut::new(&mut got[..], &recv_counts[..], &recv_displs[..]);
                self.world.all_to_all_varcount_into(&partition, &mut into);
            }
            recv_counts.iter().zip(&recv_displs).map(|(&c, &d)| got[d as usize..(d + c) as usize].to_vec()).collect()
        }

        /// MPI_Allgatherv (after an MPI_Allgather of the lengths).
        fn all_gather(&self, data: Vec<u8>) -> Vec<Vec<u8>> {
            let count = i32::try_from(data.len()).expect("a gather of over 2 GiB from one rank");
            let mut counts = vec![0i32; self.size()];
            self.world.all_gather_into(&count, &mut counts[..]);
            let displs: Vec<i32> = counts.iter().scan(0i32, |acc, &x| Some(std::mem::replace(acc, *acc + x))).collect();
            let total: usize = counts.iter().map(|&c| c as usize).sum();
            // A heap buffer of at least a byte on each side (see all_to_all).
            let mut send = Vec::with_capacity(data.len().max(1));
            send.extend_from_slice(&data);
            let mut got = vec![0u8; total.max(1)];
            {
                let mut into = PartitionMut::new(&mut got[..], &counts[..], &displs[..]);
                self.world.all_gather_varcount_into(&send[..], &mut into);
            }
            counts.iter().zip(&displs).map(|(&c, &d)| got[d as usize..(d + c) as usize].to_vec()).collect()
        }

        /// Non-blocking sends to the partners, blocking receives from them (the halo refreshes:
        /// two slab neighbours, where an all-to-all would touch every rank).
        fn exchange(&self, send: Vec<(usize, Vec<u8>)>, from: &[usize]) -> Vec<Vec<u8>> {
            mpi::request::scope(|scope| {
                let requests: Vec<_> =
                    send.iter().map(|(to, bytes)| self.world.process_at_rank(*to as i32).immediate_send(scope, &bytes[..])).collect();
                let got = from.iter().map(|&r| self.world.process_at_rank(r as i32).receive_vec::<u8>().0).collect();
                for r in requests {
                    r.wait();
                }
                got
            })
        }

        /// Non-blocking receives (into buffers of the known lengths) and sends posted, then
        /// `work`, then the waits.
        fn exchange_while(&self, send: Vec<(usize, Vec<u8>)>, from: &[(usize, usize)], work: &mut dyn FnMut()) -> Vec<Vec<u8>> {
            let mut got: Vec<Vec<u8>> = from.iter().map(|&(_, len)| vec![0u8; len]).collect();
            mpi::request::scope(|scope| {
                let receives: Vec<_> = from
                    .iter()
                    .zip(got.iter_mut())
                    .map(|(&(r, _), buf)| self.world.process_at_rank(r as i32).immediate_receive_into(scope, &mut buf[..]))
                    .collect();
                let sends: Vec<_> =
                    send.iter().map(|(to, bytes)| self.world.process_at_rank(*to as i32).immediate_send(scope, &bytes[..])).collect();
                work();
                for r in receives {
                    r.wait();
                }
                for r in sends {
                    r.wait();
                }
            });
            got
        }

        fn abort(&self, code: i32) {
            self.world.abort(code)
        }
    }

    /// MPI from initialisation to its finalisation, which dropping it does.
    static UNIVERSE: Mutex<Option<MpiUniverse>> = Mutex::new(None);

    struct MpiUniverse(#[allow(dead_code)] mpi::environment::Universe);
    // SAFETY: kept only to be dropped (MPI_Finalize) on the thread that made it.
    unsafe impl Send for MpiUniverse {}

    /// The world communicator where this process is one of several MPI ranks (MPI is
    /// initialised here, and finalised at once where there is only one).
    pub fn mpi_world() -> Option<Arc<dyn Comm>> {
        let mut slot = UNIVERSE.lock().unwrap_or_else(|e| e.into_inner());
        let (universe, _) = mpi::initialize_with_threading(mpi::Threading::Funneled)?;
        let world = universe.world();
        if world.size() <= 1 {
            return None;
        }
        *slot = Some(MpiUniverse(universe));
        Some(Arc::new(MpiComm { world }))
    }

    /// Runs `f` on this process's rank; on an error, says why and stops every rank
    /// (MPI_Abort). MPI is finalised after.
    pub fn run_mpi(comm: Arc<dyn Comm>, f: impl FnOnce(Arc<dyn Comm>) -> Result<()>) -> Result<()> {
        let r = f(comm.clone());
        if let Err(e) = &r {
            if e.downcast_ref::<Stopped>().is_none() && e.downcast_ref::<crate::run::BlowUp>().is_none() {
                eprintln!("emps: error (rank {}): {}", comm.rank(), crate::error_line(e));
                comm.abort(1);
            }
        }
        drop(comm);
        drop(UNIVERSE.lock().unwrap_or_else(|e| e.into_inner()).take());
        r
    }
}

#[cfg(feature = "mpi")]
pub use over_mpi::{mpi_world, run_mpi};
