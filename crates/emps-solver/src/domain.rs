//! One case on several processes: the communicator seam and the slab decomposition.
//!
//! The solver speaks to other ranks only through [`Comm`], two collective byte exchanges
//! (all-gather and all-to-all). Every reduction is built on them and done in rank order, so it
//! gives the same bits on every rank. [`LocalComm`] runs the ranks as threads of one process
//! (the tests, and a check without MPI); the `mpi` feature of the `emps` binary implements
//! `Comm` over MPI.
//!
//! The decomposition (issue 10):
//! - The tank is cut into slabs of whole columns of neighbour cells along x or y, whichever is
//!   longer (x where y is periodic). A rank owns the particles binned in its columns. The cuts balance a cost per column (a freely moving
//!   particle counts [`MOVING_COST`], a wall or dummy 1), and they are made again at every
//!   rebuild of the neighbour grid, so the slabs follow the water.
//! - Each rank also holds halo copies of the particles in the `per_reach` columns on either
//!   side of its slab (one search reach): every cell its particles scan. The copies are refreshed before every pass
//!   that reads neighbours' fields.
//! - Within a cell particles are ordered by id (see [`CellGrid::sort`](crate::neighbours::CellGrid::sort)),
//!   so a particle sums its neighbours in the same order as on one process, and the result is
//!   bitwise the same for any rank count.
//! - Sums over a body's particles gather the particles' terms and add them in the one-process
//!   order (by cell, then id).

use std::sync::{Arc, Condvar, Mutex, MutexGuard};

/// The collective exchanges the decomposition needs. Every rank must call each method in the
/// same sequence (as with MPI collectives).
pub trait Comm: Send + Sync {
    /// This rank, `0..size()`.
    fn rank(&self) -> usize;
    /// How many ranks.
    fn size(&self) -> usize;
    /// `send[s]` goes to rank s (`send.len() == size()`); returns what each rank sent to this
    /// one, in rank order.
    fn all_to_all(&self, send: Vec<Vec<u8>>) -> Vec<Vec<u8>>;
    /// Every rank's `data`, in rank order.
    fn all_gather(&self, data: Vec<u8>) -> Vec<Vec<u8>> {
        self.all_to_all(vec![data; self.size()])
    }
    /// Sends `send[k].1` to rank `send[k].0` and returns what each rank of `from` sent to this
    /// one, in the order of `from`: an exchange between partners only. Every rank calls it,
    /// each with its own partners (a rank that sends to r is in r's `from`). By default it goes
    /// through [`all_to_all`](Self::all_to_all).
    fn exchange(&self, send: Vec<(usize, Vec<u8>)>, from: &[usize]) -> Vec<Vec<u8>> {
        let mut out = vec![Vec::new(); self.size()];
        for (s, b) in send {
            out[s] = b;
        }
        let mut got = self.all_to_all(out);
        from.iter().map(|&s| std::mem::take(&mut got[s])).collect()
    }
    /// Like [`exchange`](Self::exchange), with `work` done while the messages travel: the
    /// sends (and, where the transport can, the receives of `from[k].1` bytes from rank
    /// `from[k].0`) are posted first, then `work` runs, then the messages are waited for.
    /// `work` must not need what arrives. By default it runs before a plain exchange.
    fn exchange_while(&self, send: Vec<(usize, Vec<u8>)>, from: &[(usize, usize)], work: &mut dyn FnMut()) -> Vec<Vec<u8>> {
        work();
        let ranks: Vec<usize> = from.iter().map(|&(r, _)| r).collect();
        self.exchange(send, &ranks)
    }
    /// Stops every rank after an error on this one, which has said why: the others stop at
    /// their next exchange (or are stopped by the MPI runtime).
    fn abort(&self, code: i32);
}

/// Ranks as threads of one process (made by [`LocalComm::ranks`]), exchanging through shared
/// memory.
pub struct LocalComm {
    rank: usize,
    shared: Arc<Shared>,
}

struct Shared {
    size: usize,
    state: Mutex<State>,
    turn: Condvar,
}

struct State {
    /// `slots[from][to]`.
    slots: Vec<Vec<Vec<u8>>>,
    arrived: usize,
    generation: u64,
    aborted: bool,
}

/// What a rank thread unwinds with when another rank stopped the run ([`Comm::abort`]).
#[derive(Debug)]
pub struct Aborted;

impl LocalComm {
    /// `n` communicators, one per rank, to be moved to `n` threads.
    pub fn ranks(n: usize) -> Vec<LocalComm> {
        let state = State { slots: vec![Vec::new(); n], arrived: 0, generation: 0, aborted: false };
        let shared = Arc::new(Shared { size: n, state: Mutex::new(state), turn: Condvar::new() });
        (0..n).map(|rank| LocalComm { rank, shared: shared.clone() }).collect()
    }

    fn lock(&self) -> MutexGuard<'_, State> {
        self.shared.state.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// Waits until every rank has arrived; unwinds with [`Aborted`] if the run was stopped.
    fn barrier<'a>(&'a self, mut st: MutexGuard<'a, State>) -> MutexGuard<'a, State> {
        let generation = st.generation;
        st.arrived += 1;
        if st.arrived == self.shared.size {
            st.arrived = 0;
            st.generation += 1;
            self.shared.turn.notify_all();
        }
        while st.generation == generation && !st.aborted {
            st = self.shared.turn.wait(st).unwrap_or_else(|e| e.into_inner());
        }
        // Stopped while waiting (a rank that got through before the stop goes on).
        if st.generation == generation {
            drop(st);
            std::panic::resume_unwind(Box::new(Aborted));
        }
        st
    }
}

impl Comm for LocalComm {
    fn rank(&self) -> usize {
        self.rank
    }

    fn size(&self) -> usize {
        self.shared.size
    }

    fn all_to_all(&self, send: Vec<Vec<u8>>) -> Vec<Vec<u8>> {
        assert_eq!(send.len(), self.shared.size, "all_to_all needs one buffer per rank");
        let mut st = self.lock();
        st.slots[self.rank] = send;
        let mut st = self.barrier(st);
        let got = (0..self.shared.size).map(|s| std::mem::take(&mut st.slots[s][self.rank])).collect();
        // Nobody writes the next exchange before everyone has read this one.
        drop(self.barrier(st));
        got
    }

    /// The sends are left in the shared slots before `work`; the ranks meet after it.
    fn exchange_while(&self, send: Vec<(usize, Vec<u8>)>, from: &[(usize, usize)], work: &mut dyn FnMut()) -> Vec<Vec<u8>> {
        let mut out = vec![Vec::new(); self.shared.size];
        for (s, b) in send {
            out[s] = b;
        }
        // The last exchange ended after every rank had read its slots: they are free.
        self.lock().slots[self.rank] = out;
        work();
        let mut st = self.barrier(self.lock());
        let got: Vec<Vec<u8>> = from.iter().map(|&(s, _)| std::mem::take(&mut st.slots[s][self.rank])).collect();
        for (b, &(s, len)) in got.iter().zip(from) {
            debug_assert_eq!(b.len(), len, "rank {s} sent {} bytes where {len} were expected", b.len());
        }
        drop(self.barrier(st));
        got
    }

    fn abort(&self, _code: i32) {
        self.lock().aborted = true;
        self.shared.turn.notify_all();
    }
}

/// Where a local particle lies in a split run, for passes that overlap a halo refresh:
/// [`INTERIOR`] particles scan no halo cell, so they are computed while the refresh travels;
/// [`EDGE`] particles (owned, within a search reach of another rank's slab) and the [`HALO`]
/// copies after it arrives.
pub const INTERIOR: u8 = 1;
pub const EDGE: u8 = 2;
pub const HALO: u8 = 4;

/// Which local particles a pass computes: those whose zone is in `run` (every one on a single
/// process, where `zone` is empty). The others are left untouched, so a pass run once over
/// [`INTERIOR`] and once over `EDGE | HALO` writes what one run over all writes.
#[derive(Clone, Copy)]
pub struct Zones<'a> {
    pub zone: &'a [u8],
    pub run: u8,
}

impl Zones<'_> {
    /// Every particle, none a halo copy.
    pub const ALL: Zones<'static> = Zones { zone: &[], run: INTERIOR | EDGE | HALO };

    /// Whether the pass computes particle i.
    #[inline(always)]
    pub fn runs(&self, i: usize) -> bool {
        self.zone.get(i).is_none_or(|&z| z & self.run != 0)
    }

    /// Whether particle i is a halo copy (computed by its owner; passes that skip halo copies
    /// give them the value they give particles they do not compute).
    #[inline(always)]
    pub fn is_halo(&self, i: usize) -> bool {
        self.zone.get(i) == Some(&HALO)
    }
}

/// Cost of a fluid or body particle against a wall or dummy particle's 1. Dry walls skip most
/// passes. Set on `emps bench` (the waiting of the wall-heavy rank fell from 15 ms per step
/// with 4 to 6 ms with 25) and checked on the study's case (docs/scaling.md).
pub const MOVING_COST: u64 = 25;

/// The largest value over all ranks (exact whatever the order).
pub fn all_max(comm: &dyn Comm, x: f64) -> f64 {
    comm.all_gather(x.to_le_bytes().to_vec())
        .iter()
        .map(|b| f64::from_le_bytes(b[..8].try_into().unwrap_or([0; 8])))
        .fold(f64::NEG_INFINITY, f64::max)
}

/// Element-wise sums over all ranks.
pub fn all_sum(comm: &dyn Comm, x: &[u64]) -> Vec<u64> {
    let mut bytes = Vec::with_capacity(8 * x.len());
    for v in x {
        bytes.extend_from_slice(&v.to_le_bytes());
    }
    let mut out = vec![0u64; x.len()];
    for b in comm.all_gather(bytes) {
        for (o, c) in out.iter_mut().zip(b.chunks_exact(8)) {
            *o += u64::from_le_bytes(c.try_into().unwrap_or([0; 8]));
        }
    }
    out
}

/// Element-wise "any" over all ranks.
pub fn all_any(comm: &dyn Comm, x: &mut [bool]) {
    let bytes: Vec<u8> = x.iter().map(|&b| b as u8).collect();
    for b in comm.all_gather(bytes) {
        for (o, &c) in x.iter_mut().zip(&b) {
            *o |= c != 0;
        }
    }
}

/// Slab cuts: rank r owns columns `cuts[r]..cuts[r + 1]` of `cost.len()`, each rank at least
/// one, the prefix cost at each cut the first to reach its share. None when there are fewer
/// columns than ranks.
pub fn cuts(cost: &[u64], ranks: usize) -> Option<Vec<usize>> {
    let n = cost.len();
    if ranks == 0 || n < ranks {
        return None;
    }
    let total: u128 = cost.iter().map(|&c| c as u128).sum();
    let mut out = vec![0usize; ranks + 1];
    out[ranks] = n;
    let mut prefix: u128 = 0;
    let mut c = 0usize;
    for r in 1..ranks {
        // First column boundary where the cost to its left reaches r / ranks of the total.
        while c < n && prefix * (ranks as u128) < (r as u128) * total {
            prefix += cost[c] as u128;
            c += 1;
        }
        out[r] = c.clamp(out[r - 1] + 1, n - (ranks - r));
        // Keep the running prefix in step with the clamped cut.
        while c < out[r] {
            prefix += cost[c] as u128;
            c += 1;
        }
        while c > out[r] {
            c -= 1;
            prefix -= cost[c] as u128;
        }
    }
    Some(out)
}

/// A little-endian writer and reader for the particle records.
pub(crate) struct Writer(pub Vec<u8>);

impl Writer {
    pub fn f64(&mut self, v: f64) {
        self.0.extend_from_slice(&v.to_le_bytes());
    }
    pub fn u32(&mut self, v: u32) {
        self.0.extend_from_slice(&v.to_le_bytes());
    }
    pub fn u16(&mut self, v: u16) {
        self.0.extend_from_slice(&v.to_le_bytes());
    }
    pub fn u8(&mut self, v: u8) {
        self.0.push(v);
    }
    pub fn vec3(&mut self, v: glam::DVec3) {
        self.f64(v.x);
        self.f64(v.y);
        self.f64(v.z);
    }
}

pub(crate) struct Reader<'a> {
    bytes: &'a [u8],
    at: usize,
}

impl<'a> Reader<'a> {
    pub fn new(bytes: &'a [u8]) -> Reader<'a> {
        Reader { bytes, at: 0 }
    }
    pub fn done(&self) -> bool {
        self.at >= self.bytes.len()
    }
    fn take<const N: usize>(&mut self) -> [u8; N] {
        let mut b = [0u8; N];
        b.copy_from_slice(&self.bytes[self.at..self.at + N]);
        self.at += N;
        b
    }
    pub fn f64(&mut self) -> f64 {
        f64::from_le_bytes(self.take())
    }
    pub fn u32(&mut self) -> u32 {
        u32::from_le_bytes(self.take())
    }
    pub fn u16(&mut self) -> u16 {
        u16::from_le_bytes(self.take())
    }
    pub fn u8(&mut self) -> u8 {
        self.take::<1>()[0]
    }
    pub fn vec3(&mut self) -> glam::DVec3 {
        glam::DVec3::new(self.f64(), self.f64(), self.f64())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cuts_balance_cost_and_leave_no_rank_empty() {
        assert_eq!(cuts(&[1, 1, 1, 1], 2), Some(vec![0, 2, 4]));
        assert_eq!(cuts(&[8, 1, 1, 1, 1, 1, 1, 1, 1], 2), Some(vec![0, 1, 9]));
        // All the cost in one column: every rank still gets a column.
        assert_eq!(cuts(&[0, 0, 100, 0, 0], 3), Some(vec![0, 3, 4, 5]));
        assert_eq!(cuts(&[0, 0, 0, 0, 0, 100], 3), Some(vec![0, 4, 5, 6]));
        assert_eq!(cuts(&[1, 2], 3), None);
        // Against a brute-force search of the best split for two ranks.
        let cost: Vec<u64> = (0..40).map(|i| (i * 7919 % 13) as u64).collect();
        let c = cuts(&cost, 2).unwrap();
        let total: u64 = cost.iter().sum();
        let left: u64 = cost[..c[1]].iter().sum();
        assert!(2 * left >= total && 2 * (left - cost[c[1] - 1]) < total);
    }

    #[test]
    fn local_ranks_exchange_in_rank_order() {
        let comms = LocalComm::ranks(3);
        let results: Vec<(Vec<Vec<u8>>, f64, Vec<u64>)> = std::thread::scope(|s| {
            let handles: Vec<_> = comms
                .iter()
                .map(|c| {
                    s.spawn(move || {
                        let r = c.rank() as u8;
                        let got = c.all_to_all((0..3).map(|to| vec![r, to as u8]).collect());
                        let m = all_max(c, r as f64 * 1.5);
                        let sum = all_sum(c, &[r as u64, 1]);
                        (got, m, sum)
                    })
                })
                .collect();
            handles.into_iter().map(|h| h.join().unwrap()).collect()
        });
        for (me, (got, m, sum)) in results.iter().enumerate() {
            assert_eq!(got, &(0..3).map(|from| vec![from as u8, me as u8]).collect::<Vec<_>>());
            assert_eq!(*m, 3.0);
            assert_eq!(sum, &vec![3, 3]);
        }
    }
}
