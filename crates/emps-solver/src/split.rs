//! The split backend: one rank of a case cut into slabs (see [`crate::domain`]). It wraps the
//! [`Cpu`] backend over the rank's slab and halo and adds the exchanges: migration and the halo
//! at each grid rebuild, halo refreshes between passes (overlapped with the interior's work),
//! reductions in the one-process order, and the gather that output observes.

use std::sync::atomic::{AtomicU8, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use glam::DVec3;

use crate::backend::{Backend, BodyTerm, Gathered, Setup, State};
use crate::cpu::Cpu;
use crate::domain::{all_any, all_max, all_sum, cuts, Comm, Reader, Writer, Zones, EDGE, HALO, INTERIOR, MOVING_COST};
use crate::neighbours::{CellGrid, Filter, OUTSIDE};
use crate::params::{Parameters, WallPressure};
use crate::particles::{take_in_order, take_in_order_through, Kind, Particles};
use crate::rigid_body::TangentialSpring;
use crate::simulation::{GridState, SetupError, Simulation};

/// Fields a halo refresh carries.
pub(crate) const POS: u8 = 1;
pub(crate) const VEL: u8 = 2;
pub(crate) const PRESSURE: u8 = 4;
pub(crate) const STATUS: u8 = 8;
pub(crate) const NUMBER_DENSITY: u8 = 16;

/// The arrays a halo refresh overwrites (None: not carried).
struct Parts<'a> {
    pos: Option<&'a mut [DVec3]>,
    vel: Option<&'a mut [DVec3]>,
    pressure: Option<&'a mut [f64]>,
    status: Option<&'a [AtomicU8]>,
    number_density: Option<&'a mut [f64]>,
    /// The packing correction's sums (see [`crate::pressure_gradient`]).
    packing: Option<&'a mut [crate::number_density::PackedSum]>,
}

impl<'a> Parts<'a> {
    /// The particles' arrays of `fields`.
    fn of(p: &'a mut Particles, status: &'a [AtomicU8], fields: u8) -> Parts<'a> {
        let pick = |f: u8| fields & f != 0;
        Parts {
            pos: pick(POS).then_some(&mut p.pos[..]),
            vel: pick(VEL).then_some(&mut p.vel[..]),
            pressure: pick(PRESSURE).then_some(&mut p.pressure[..]),
            status: pick(STATUS).then_some(status),
            number_density: pick(NUMBER_DENSITY).then_some(&mut p.number_density[..]),
            packing: None,
        }
    }
}

/// What one rank holds of the decomposition.
pub(crate) struct Dist {
    pub comm: Arc<dyn Comm>,
    /// Per local particle, in the particles' order: [`HALO`] for a copy of another rank's
    /// particle, else [`INTERIOR`] or [`EDGE`] (see [`Zones`]).
    pub zone: Vec<u8>,
    /// Per rank: local indices of owned particles whose fields go to it, in local order.
    send: Vec<Vec<u32>>,
    /// Per rank: local indices of the halo copies of its particles, in local order (the same
    /// particles in the same order as its `send` to this rank: both are by cell, then id).
    recv: Vec<Vec<u32>>,
    /// The ranks with a non-empty `send` list, and with a non-empty `recv` list.
    to: Vec<usize>,
    from: Vec<usize>,
    /// Rank r owns the grid's columns `cuts[r]..cuts[r + 1]` across the slab axis (unpadded
    /// column numbers).
    pub cuts: Vec<usize>,
    /// The slab axis (0: x, 1: y) and the cell-index stride and grid size along it.
    axis: usize,
    stride: usize,
    dim: usize,
    /// Halo width in columns.
    width: usize,
    /// Padding columns before column 0 of the grid.
    pad: usize,
    /// Bytes this rank has sent (halos, migration, reductions of body terms).
    pub bytes_sent: u64,
    /// Time spent in exchanges.
    pub comm_time: Duration,
}

/// Traffic and time of a rank's exchanges so far.
#[derive(Clone, Copy, Debug, Default, serde::Serialize)]
pub struct CommStats {
    pub rank: usize,
    pub ranks: usize,
    /// The axis cut into slabs (0: x, 1: y).
    pub slab_axis: usize,
    /// Particles this rank owns now.
    pub owned: usize,
    /// Halo copies it holds now.
    pub halo: usize,
    /// Owned particles that read no halo copy: computed while a halo refresh travels.
    pub interior: usize,
    pub bytes_sent: u64,
    pub seconds: f64,
}

impl Dist {
    fn rank(&self) -> usize {
        self.comm.rank()
    }

    /// The owned particles (not halo copies).
    fn owned(&self) -> Zones<'_> {
        Zones { zone: &self.zone, run: INTERIOR | EDGE }
    }

    /// Unpadded column (along the slab axis) of grid cell `c`.
    #[inline]
    fn column(&self, c: u32) -> usize {
        (c as usize / self.stride) % self.dim - self.pad
    }

    /// Owner of unpadded column c.
    fn owner(&self, c: usize) -> usize {
        self.cuts.partition_point(|&x| x <= c) - 1
    }

    /// The ranks whose slabs lie within a halo width of column c: the only ones whose halo can
    /// take it (so a particle is not tested against every rank).
    fn near(&self, c: usize) -> std::ops::RangeInclusive<usize> {
        let last = self.cuts[self.cuts.len() - 1] - 1;
        self.owner(c.saturating_sub(self.width))..=self.owner((c + self.width).min(last))
    }

    /// Whether rank s's halo takes column c (within `width` of its slab, outside it).
    fn halo_of(&self, s: usize, c: usize) -> bool {
        let (lo, hi) = (self.cuts[s], self.cuts[s + 1]);
        (c + self.width >= lo && c < lo) || (c >= hi && c < hi + self.width)
    }

    /// `out[s]` to each rank s of `to`; what each rank of `from` sent, by rank (empty for the
    /// others).
    fn between(&mut self, mut out: Vec<Vec<u8>>, to: &[usize], from: &[usize]) -> Vec<Vec<u8>> {
        let t = Instant::now();
        let send: Vec<(usize, Vec<u8>)> = to.iter().map(|&s| (s, std::mem::take(&mut out[s]))).collect();
        self.bytes_sent += send.iter().map(|(_, b)| b.len() as u64).sum::<u64>();
        let got = self.comm.exchange(send, from);
        let mut by_rank = vec![Vec::new(); self.comm.size()];
        for (&s, b) in from.iter().zip(got) {
            by_rank[s] = b;
        }
        self.comm_time += t.elapsed();
        by_rank
    }

    fn exchange(&mut self, send: Vec<Vec<u8>>) -> Vec<Vec<u8>> {
        let t = Instant::now();
        let me = self.rank();
        self.bytes_sent += send.iter().enumerate().filter(|(s, _)| *s != me).map(|(_, b)| b.len() as u64).sum::<u64>();
        let got = self.comm.all_to_all(send);
        self.comm_time += t.elapsed();
        got
    }

    /// Sends `fields` of the owned particles in the other ranks' halos and overwrites the halo
    /// copies here with their owners' values, with the packing correction's sums in the same
    /// exchange where `packing` is given.
    pub fn refresh_with(
        &mut self,
        p: &mut Particles,
        status: &[AtomicU8],
        fields: u8,
        packing: Option<&mut [crate::number_density::PackedSum]>,
    ) {
        self.refresh_parts(Parts { packing, ..Parts::of(p, status, fields) });
    }

    fn refresh_parts(&mut self, mut f: Parts) {
        let out = self.pack(&f);
        let (to, from) = (self.to.clone(), self.from.clone());
        let got = self.between(out, &to, &from);
        self.unpack(&got, &mut f);
    }

    /// Bytes per particle of a refresh of `fields`.
    fn record_bytes(fields: u8) -> usize {
        let pick = |f: u8, b: usize| if fields & f != 0 { b } else { 0 };
        pick(POS, 24) + pick(VEL, 24) + pick(PRESSURE, 8) + pick(STATUS, 1) + pick(NUMBER_DENSITY, 8)
    }

    /// What each rank gets of a refresh (empty for ranks not in `to`).
    fn pack(&self, f: &Parts) -> Vec<Vec<u8>> {
        let size = self.comm.size();
        let mut out = Vec::with_capacity(size);
        for s in 0..size {
            let mut w = Writer(Vec::new());
            for &i in &self.send[s] {
                let i = i as usize;
                if let Some(v) = &f.pos {
                    w.vec3(v[i]);
                }
                if let Some(v) = &f.vel {
                    w.vec3(v[i]);
                }
                if let Some(v) = &f.pressure {
                    w.f64(v[i]);
                }
                if let Some(v) = f.status {
                    w.u8(v.get(i).map_or(0, |s| s.load(Ordering::Relaxed)));
                }
                if let Some(v) = &f.number_density {
                    w.f64(v[i]);
                }
                if let Some(v) = &f.packing {
                    for c in v[i].0 {
                        w.u16(c as u16);
                    }
                }
            }
            out.push(w.0);
        }
        out
    }

    /// Overwrites the halo copies with what their owners sent (`got[s]` from rank s).
    fn unpack(&self, got: &[Vec<u8>], f: &mut Parts) {
        for (s, bytes) in got.iter().enumerate() {
            let mut r = Reader::new(bytes);
            for &i in &self.recv[s] {
                let i = i as usize;
                if let Some(v) = &mut f.pos {
                    v[i] = r.vec3();
                }
                if let Some(v) = &mut f.vel {
                    v[i] = r.vec3();
                }
                if let Some(v) = &mut f.pressure {
                    v[i] = r.f64();
                }
                if let Some(v) = f.status {
                    let m = r.u8();
                    if let Some(st) = v.get(i) {
                        st.store(m, Ordering::Relaxed);
                    }
                }
                if let Some(v) = &mut f.number_density {
                    v[i] = r.f64();
                }
                if let Some(v) = &mut f.packing {
                    v[i] = crate::number_density::PackedSum([r.u16() as i16, r.u16() as i16, r.u16() as i16]);
                }
            }
        }
    }

    /// The marks set on halo copies (a body particle here needs the pressure of another rank's
    /// wall) go back to their owners, which keep the larger mark.
    pub fn return_marks(&mut self, status: &[AtomicU8]) {
        let size = self.comm.size();
        let out: Vec<Vec<u8>> =
            (0..size).map(|s| self.recv[s].iter().map(|&i| status[i as usize].load(Ordering::Relaxed)).collect()).collect();
        let (to, from) = (self.from.clone(), self.to.clone());
        let got = self.between(out, &to, &from);
        for (s, bytes) in got.iter().enumerate() {
            for (&i, &m) in self.send[s].iter().zip(bytes) {
                status[i as usize].fetch_max(m, Ordering::Relaxed);
            }
        }
    }

    /// Sum over ranks.
    pub fn sum(&mut self, x: usize) -> usize {
        let t = Instant::now();
        let s = all_sum(&*self.comm, &[x as u64])[0] as usize;
        self.comm_time += t.elapsed();
        s
    }

    pub fn max(&mut self, x: f64) -> f64 {
        let t = Instant::now();
        let m = all_max(&*self.comm, x);
        self.comm_time += t.elapsed();
        m
    }

    /// Terms `(cell, id, value)` of the owned particles of every rank, in the one-process
    /// order (by cell, then id), on every rank.
    pub fn in_global_order<T>(
        &mut self,
        terms: Vec<(u32, u32, T)>,
        put: impl Fn(&mut Writer, &T),
        get: impl Fn(&mut Reader) -> T,
    ) -> Vec<T> {
        let mut w = Writer(Vec::new());
        for (c, id, t) in &terms {
            w.u32(*c);
            w.u32(*id);
            put(&mut w, t);
        }
        let size = self.comm.size();
        let t0 = Instant::now();
        self.bytes_sent += w.0.len() as u64 * (size as u64 - 1);
        let all = self.comm.all_gather(w.0);
        self.comm_time += t0.elapsed();
        let mut out = Vec::new();
        for bytes in &all {
            let mut r = Reader::new(bytes);
            while !r.done() {
                let (c, id) = (r.u32(), r.u32());
                out.push((c, id, get(&mut r)));
            }
        }
        out.sort_unstable_by_key(|&(c, id, _)| (c, id));
        out.into_iter().map(|(_, _, t)| t).collect()
    }
}

impl crate::wall_pressure::Ranks for Dist {
    fn owned(&self, i: usize) -> bool {
        self.zone[i] != HALO
    }

    fn sync(&mut self, pressure: &mut [f64], status: &[AtomicU8]) {
        self.refresh_parts(Parts {
            pos: None,
            vel: None,
            pressure: Some(pressure),
            status: Some(status),
            number_density: None,
            packing: None,
        });
    }

    fn sum(&mut self, x: usize) -> usize {
        Dist::sum(self, x)
    }
}

/// A particle's whole record, for migration, halos and the gather. Its density-diffusion
/// offset and its packing average each follow a flag (every rank has them or none: the first
/// densities and the first gradient of a run set them, on every rank).
fn put_record(w: &mut Writer, p: &Particles, i: usize, cell: u32) {
    w.u32(cell);
    w.vec3(p.pos[i]);
    w.vec3(p.vel[i]);
    w.u8(p.kind[i] as u8);
    w.u16(p.group[i]);
    w.u32(p.id[i]);
    w.f64(p.pressure[i]);
    w.f64(p.number_density[i]);
    match p.density_offset.get(i) {
        Some(&o) => {
            w.u8(1);
            w.f64(o);
        }
        None => w.u8(0),
    }
    match p.packing_average.get(i) {
        Some(a) => {
            w.u8(1);
            for c in a {
                w.u32(c.to_bits());
            }
        }
        None => w.u8(0),
    }
}

fn get_record(r: &mut Reader, p: &mut Particles, cells: &mut Vec<u32>) {
    cells.push(r.u32());
    p.pos.push(r.vec3());
    p.vel.push(r.vec3());
    p.kind.push(match r.u8() {
        0 => Kind::Fluid,
        1 => Kind::Wall,
        2 => Kind::Dummy,
        _ => Kind::Rigid,
    });
    p.group.push(r.u16());
    p.id.push(r.u32());
    p.pressure.push(r.f64());
    p.number_density.push(r.f64());
    if r.u8() == 1 {
        p.density_offset.push(r.f64());
    }
    if r.u8() == 1 {
        p.packing_average.push([0; 3].map(|_| f32::from_bits(r.u32())));
    }
    debug_assert!(p.density_offset.is_empty() || p.density_offset.len() == p.len(), "a record without a density offset among ones with");
    debug_assert!(p.packing_average.is_empty() || p.packing_average.len() == p.len(), "a record without a packing average among ones with");
}

/// One rank of a split simulation: the CPU backend over this rank's slab and halo, and the
/// decomposition.
pub struct Split {
    cpu: Cpu,
    dist: Dist,
}

impl Split {
    /// Cuts `st`, the whole case (every rank builds it), down to this rank's slab and halo.
    /// Collective.
    pub(crate) fn new(mut cpu: Cpu, st: &mut State, params: &Parameters, comm: Arc<dyn Comm>) -> Result<Split, SetupError> {
        let size = comm.size();
        let axis = Simulation::slab_axis(params);
        let grid = &cpu.grid;
        let pad = grid.per_reach[axis];
        let columns = grid.dims[axis] - 2 * pad;
        debug_assert_eq!(columns, Simulation::slab_columns(params));
        let stride = if axis == 0 { 1 } else { grid.dims[0] };
        let dim = grid.dims[axis];
        let column = |c: u32| (c as usize / stride) % dim - pad;
        // Every rank holds the whole case: the costs are global already.
        let mut cost = vec![0u64; columns];
        for (i, &c) in grid.cell.iter().enumerate() {
            cost[column(c)] += if st.particles.kind[i].moves_freely() { MOVING_COST } else { 1 };
        }
        let cuts = cuts(&cost, size).ok_or(SetupError::TooManyRanks { ranks: size, columns })?;
        let mut dist = Dist {
            comm,
            zone: Vec::new(),
            send: Vec::new(),
            recv: Vec::new(),
            to: Vec::new(),
            from: Vec::new(),
            cuts,
            axis,
            stride,
            dim,
            width: pad,
            pad,
            bytes_sent: 0,
            comm_time: Duration::ZERO,
        };
        let me = dist.rank();
        let (mut keep, mut zone) = (Vec::new(), Vec::new());
        for (i, &c) in grid.cell.iter().enumerate() {
            let col = dist.column(c);
            let own = dist.owner(col) == me;
            if own || dist.halo_of(me, col) {
                keep.push(i as u32);
                zone.push(if own { INTERIOR } else { HALO });
            }
        }
        st.particles.select(&keep);
        let cells: Vec<u32> = keep.iter().map(|&i| cpu.grid.cell[i as usize]).collect();
        // A subset of particles in (cell, id) order is still in that order.
        let restored = cpu.grid.restore(&cells);
        debug_assert!(restored);
        dist.zone = zone;
        cpu.next_vel.resize(st.particles.len(), DVec3::ZERO);
        let mut split = Split { cpu, dist };
        split.index_halo();
        split.mark_blocks_everywhere(st);
        split.cpu.grid.refresh_positions(&st.particles.pos);
        Ok(split)
    }

    /// Runs `f` on the CPU backend over every local particle (halo copies marked as such).
    fn over_all<R>(&mut self, f: impl FnOnce(&mut Cpu, Zones<'_>) -> R) -> R {
        f(&mut self.cpu, Zones { zone: &self.dist.zone, run: INTERIOR | EDGE | HALO })
    }

    /// Refreshes the halo copies' `fields` (none: they are fresh) while `pass` computes the
    /// particles that read no halo copy ([`INTERIOR`]), then runs `pass` on the others
    /// (`EDGE | HALO`) once the refresh is in. Each particle's result is the same as from one
    /// pass over all (the passes write only the particles they compute, from their
    /// neighbours).
    fn refresh_during(&mut self, st: &mut State, fields: u8, pass: impl Fn(&mut Cpu, &mut State, Zones<'_>)) {
        let d = &mut self.dist;
        if fields == 0 {
            pass(&mut self.cpu, st, Zones { zone: &d.zone, run: INTERIOR | EDGE | HALO });
            return;
        }
        let mut out = d.pack(&Parts::of(&mut st.particles, &self.cpu.status, fields));
        let send: Vec<(usize, Vec<u8>)> = d.to.iter().map(|&s| (s, std::mem::take(&mut out[s]))).collect();
        d.bytes_sent += send.iter().map(|(_, b)| b.len() as u64).sum::<u64>();
        let bytes = Dist::record_bytes(fields);
        let from: Vec<(usize, usize)> = d.from.iter().map(|&s| (s, d.recv[s].len() * bytes)).collect();
        let t = Instant::now();
        let mut busy = Duration::ZERO;
        let cpu = &mut self.cpu;
        let got = d.comm.exchange_while(send, &from, &mut || {
            let t = Instant::now();
            pass(cpu, st, Zones { zone: &d.zone, run: INTERIOR });
            busy += t.elapsed();
        });
        d.comm_time += t.elapsed().saturating_sub(busy);
        let mut by_rank = vec![Vec::new(); d.comm.size()];
        for (&(s, _), b) in from.iter().zip(got) {
            by_rank[s] = b;
        }
        d.unpack(&by_rank, &mut Parts::of(&mut st.particles, &self.cpu.status, fields));
        if fields & POS != 0 {
            for &s in &d.from {
                self.cpu.grid.refresh_positions_of(&st.particles.pos, &d.recv[s]);
            }
        }
        pass(&mut self.cpu, st, Zones { zone: &d.zone, run: EDGE | HALO });
    }

    /// Send and receive lists from the sorted particles, the cuts and the halo marks; the owned
    /// particles' zones (interior or edge).
    fn index_halo(&mut self) {
        let d = &mut self.dist;
        let size = d.comm.size();
        let me = d.rank();
        let (lo, hi, last) = (d.cuts[me], d.cuts[me + 1], d.cuts[size]);
        let (mut send, mut recv) = (vec![Vec::new(); size], vec![Vec::new(); size]);
        for (i, &c) in self.cpu.grid.cell.iter().enumerate() {
            let col = d.column(c);
            let halo = d.zone[i] == HALO;
            // A particle scans the columns within `width` of its own: interior where they are
            // all this rank's (or beyond the tank's ends).
            if !halo {
                d.zone[i] = if (lo > 0 && col < lo + d.width) || (hi < last && col + d.width >= hi) { EDGE } else { INTERIOR };
            }
            if halo {
                recv[d.owner(col)].push(i as u32);
            } else {
                for s in d.near(col) {
                    if s != me && d.halo_of(s, col) {
                        send[s].push(i as u32);
                    }
                }
            }
        }
        d.to = (0..size).filter(|&s| !send[s].is_empty()).collect();
        d.from = (0..size).filter(|&s| !recv[s].is_empty()).collect();
        d.send = send;
        d.recv = recv;
    }

    /// Marks the blocks with freely moving particles, over all ranks' particles.
    fn mark_blocks_everywhere(&mut self, st: &State) {
        let kind = &st.particles.kind;
        self.cpu.grid.mark_blocks(|i| kind[i].moves_freely());
        let t = Instant::now();
        let mut flags = self.cpu.grid.block_flags().to_vec();
        all_any(&*self.dist.comm, &mut flags);
        self.cpu.grid.set_block_flags(&flags);
        self.dist.comm_time += t.elapsed();
    }

    /// The grid rebuild of a split simulation: drops the halo, bins the owned particles (those
    /// outside the domain are taken out), cuts the slabs again by cost, sends particles to
    /// their new owners, builds the halo, and sorts by cell and id.
    fn sort(&mut self, st: &mut State) {
        let (d, cpu) = (&mut self.dist, &mut self.cpu);
        let size = d.comm.size();
        let me = d.rank();
        let p = &mut st.particles;
        let owned: Vec<u32> = (0..p.len() as u32).filter(|&i| d.zone[i as usize] != HALO).collect();
        p.select(&owned);
        if cpu.grid.periodic_y().is_some() {
            for x in &mut p.pos {
                if x.is_finite() {
                    *x = cpu.grid.wrap(*x);
                }
            }
        }
        let n = p.len();
        let mut cells: Vec<u32> = p.pos.iter().map(|x| if x.is_finite() { cpu.grid.cell_of(*x) } else { OUTSIDE }).collect();
        let inside: Vec<u32> = (0..n as u32).filter(|&i| cells[i as usize] != OUTSIDE).collect();
        for (i, &c) in cells.iter().enumerate() {
            if c == OUTSIDE {
                st.removed[p.kind[i] as usize] += 1;
            }
        }
        p.select(&inside);
        take_in_order(&mut cells, &inside);
        // New cuts from the cost of every rank's particles.
        let (stride, dim, pad) = (d.stride, d.dim, d.pad);
        let column = |c: u32| (c as usize / stride) % dim - pad;
        let mut cost = vec![0u64; d.cuts[size]];
        for (i, &c) in cells.iter().enumerate() {
            cost[column(c)] += if p.kind[i].moves_freely() { MOVING_COST } else { 1 };
        }
        let t = Instant::now();
        let cost = all_sum(&*d.comm, &cost);
        d.comm_time += t.elapsed();
        if let Some(c) = cuts(&cost, size) {
            d.cuts = c;
        }
        // Migration to the new owners.
        let mut out: Vec<Writer> = (0..size).map(|_| Writer(Vec::new())).collect();
        let mut stay = Vec::new();
        for (i, &c) in cells.iter().enumerate() {
            let o = d.owner(column(c));
            if o == me {
                stay.push(i as u32);
            } else {
                put_record(&mut out[o], p, i, c);
            }
        }
        let got = d.exchange(out.into_iter().map(|w| w.0).collect());
        p.select(&stay);
        take_in_order(&mut cells, &stay);
        for bytes in &got {
            let mut r = Reader::new(bytes);
            while !r.done() {
                get_record(&mut r, p, &mut cells);
            }
        }
        // Halo copies for the ranks whose reach covers an owned column.
        let mut out: Vec<Writer> = (0..size).map(|_| Writer(Vec::new())).collect();
        for (i, &c) in cells.iter().enumerate() {
            let col = column(c);
            for s in d.near(col) {
                if s != me && d.halo_of(s, col) {
                    put_record(&mut out[s], p, i, c);
                }
            }
        }
        let owned_count = p.len();
        let got = d.exchange(out.into_iter().map(|w| w.0).collect());
        for bytes in &got {
            let mut r = Reader::new(bytes);
            while !r.done() {
                get_record(&mut r, p, &mut cells);
            }
        }
        let mut zone: Vec<u8> = (0..p.len()).map(|i| if i >= owned_count { HALO } else { INTERIOR }).collect();
        // Sort everything held by cell, then id.
        let mut permutation = Vec::new();
        cpu.grid.sort(&cells, &p.id, &mut permutation);
        drop(cells);
        let perm = &permutation;
        take_in_order_through(&mut p.pos, perm, &mut cpu.next_vel);
        take_in_order_through(&mut p.vel, perm, &mut cpu.next_vel);
        take_in_order(&mut p.kind, perm);
        take_in_order(&mut p.group, perm);
        take_in_order(&mut p.id, perm);
        if !p.density_offset.is_empty() {
            take_in_order(&mut p.density_offset, perm);
        }
        if !p.packing_average.is_empty() {
            take_in_order(&mut p.packing_average, perm);
        }
        take_in_order(&mut zone, perm);
        d.zone = zone;
        // As in the CPU rebuild: the densities and pressures are computed afresh for every
        // particle before anything reads them, so they are not reordered.
        let kept = p.len();
        p.pressure.resize(kept, 0.0);
        p.number_density.resize(kept, 0.0);
        cpu.next_vel.resize(kept, DVec3::ZERO);
        self.index_halo();
        self.mark_blocks_everywhere(st);
        self.cpu.drift = 0.0;
    }
}

impl Backend for Split {
    fn rebuild_if_needed(&mut self, st: &mut State, setup: Setup<'_>) -> bool {
        if !self.cpu.stale(setup.params) {
            return false;
        }
        self.sort(st);
        true
    }

    fn viscosity(&mut self, st: &mut State, setup: Setup<'_>, fresh: bool) {
        self.cpu.grid.refresh_positions(&st.particles.pos);
        // After a rebuild the halo holds its owners' positions and velocities already: the
        // rebuild sent whole records, and a gate's or paddle's velocity comes out the same on
        // every rank from the same position.
        self.refresh_during(st, if fresh { 0 } else { POS | VEL }, |cpu, st, zones| cpu.viscosity_pass(st, setup, zones));
    }

    fn predictor(&mut self, st: &mut State, setup: Setup<'_>) {
        let moved = self.over_all(|cpu, zones| cpu.predictor_move(st, setup.params.dt, zones));
        self.cpu.drift += self.dist.max(moved);
    }

    fn collision(&mut self, st: &mut State, setup: Setup<'_>, fresh: bool) {
        self.cpu.grid.refresh_positions(&st.particles.pos);
        self.refresh_during(st, if fresh { 0 } else { POS | VEL }, |cpu, st, zones| cpu.collision_pass(st, setup, zones));
        let moved = self.over_all(|cpu, zones| cpu.apply_velocity_change(st, setup.params.dt, zones));
        self.cpu.drift += self.dist.max(moved);
    }

    fn density_pressure(&mut self, st: &mut State, setup: Setup<'_>, fresh: bool) -> usize {
        // The passes up to the pressure gradient read the halo's positions, not its velocities.
        self.cpu.grid.refresh_positions(&st.particles.pos);
        let mode = setup.params.wall_pressure;
        self.cpu.reset_status(st.particles.len(), mode);
        if setup.params.density_diffusion == 0.0 {
            self.refresh_during(st, if fresh { 0 } else { POS }, |cpu, st, zones| cpu.density_pass(st, setup, zones));
        } else {
            // Density diffusion reads its fluid neighbours' densities with their offsets: the
            // owned particles' sums and offsets first, then the halo gets its owners' densities,
            // then the owned fluid takes its diffusion step. Fused with the gradient's pass, the
            // step reads the halo's densities sent with the pressures below.
            self.refresh_during(st, if fresh { 0 } else { POS }, |cpu, st, zones| cpu.summed_densities(st, setup, zones));
            self.cpu.add_density_offsets(st, setup, self.dist.owned());
            if setup.params.fused_diffusion {
                self.cpu.offset_pressures(st, setup, self.dist.owned());
            } else {
                self.dist.refresh_with(&mut st.particles, &self.cpu.status, NUMBER_DENSITY, None);
                self.cpu.diffusion_step(st, setup, self.dist.owned(), true);
            }
        }
        // Marks made here on other ranks' walls go home; then the halo gets the owners' values.
        if mode == WallPressure::Extrapolated {
            self.dist.return_marks(&self.cpu.status);
        }
        // The packing correction's mean reads its fluid neighbours' sums.
        let packing = (setup.params.packing_correction > 0.0).then_some(&mut self.cpu.packing[..]);
        let densities = if setup.params.density_diffusion > 0.0 && setup.params.fused_diffusion { NUMBER_DENSITY } else { 0 };
        self.dist.refresh_with(&mut st.particles, &self.cpu.status, PRESSURE | STATUS | densities, packing);
        self.cpu.extrapolate(st, setup, &mut self.dist)
    }

    fn gradient(&mut self, st: &mut State, setup: Setup<'_>) {
        self.over_all(|cpu, zones| cpu.gradient_pass(st, setup, zones));
    }

    fn corrector(&mut self, st: &mut State, setup: Setup<'_>) {
        let moved = self.over_all(|cpu, zones| cpu.apply_velocity_change(st, setup.params.dt, zones));
        self.cpu.drift += self.dist.max(moved);
    }

    fn moved(&mut self, local: f64) {
        self.cpu.drift += self.dist.max(local);
    }

    fn zones(&self) -> Zones<'_> {
        Zones { zone: &self.dist.zone, run: INTERIOR | EDGE | HALO }
    }

    fn body_terms(&mut self, terms: Vec<BodyTerm>) -> Vec<(u16, DVec3, DVec3)> {
        self.dist.in_global_order(
            terms,
            |w, t| {
                w.u16(t.0);
                w.vec3(t.1);
                w.vec3(t.2);
            },
            |r| (r.u16(), r.vec3(), r.vec3()),
        )
    }

    /// Every rank gets every body's springs (each pair's key is unique, so the order after the
    /// caller's sort is the one-process one).
    fn springs(&mut self, springs: Vec<Vec<TangentialSpring>>) -> Vec<Vec<TangentialSpring>> {
        let bodies = springs.len();
        let terms = springs.iter().enumerate().flat_map(|(b, s)| s.iter().map(move |t| (t.particle, t.other, (b as u16, *t)))).collect();
        let gathered = self.dist.in_global_order(
            terms,
            |w, (b, t)| {
                w.u16(*b);
                w.u32(t.particle);
                w.u32(t.other);
                w.vec3(t.stretch);
            },
            |r| (r.u16(), TangentialSpring { particle: r.u32(), other: r.u32(), stretch: r.vec3() }),
        );
        let mut out = vec![Vec::new(); bodies];
        for (b, t) in gathered {
            out[b as usize].push(t);
        }
        out
    }

    fn worst_particle(&mut self, st: &State, local: Option<(f64, usize)>) -> Option<(f64, u32, Kind)> {
        let (p, d) = (&st.particles, &mut self.dist);
        let mut w = Writer(Vec::new());
        if let Some((s, i)) = local {
            w.f64(s);
            w.u32(self.cpu.grid.cell[i]);
            w.u32(p.id[i]);
            w.u8(p.kind[i] as u8);
        }
        let t = Instant::now();
        let all = d.comm.all_gather(w.0);
        d.comm_time += t.elapsed();
        let mut best: Option<(f64, u32, u32, u8)> = None;
        for bytes in &all {
            if bytes.is_empty() {
                continue;
            }
            let mut r = Reader::new(bytes);
            let cand = (r.f64(), r.u32(), r.u32(), r.u8());
            best = match best {
                Some(b) if !(cand.0 > b.0 || (cand.0 == b.0 && (cand.1, cand.2) < (b.1, b.2))) => Some(b),
                _ => Some(cand),
            };
        }
        best.map(|(s, _, id, k)| (s, id, [Kind::Fluid, Kind::Wall, Kind::Dummy, Kind::Rigid][k as usize & 3]))
    }

    fn gather(&mut self, st: &State, boxes: Option<&[(DVec3, DVec3)]>, unreached: usize) -> Gathered {
        let (d, cpu, p) = (&mut self.dist, &self.cpu, &st.particles);
        let mut w = Writer(Vec::new());
        let picked: Vec<usize> = match boxes {
            None => (0..p.len()).filter(|&i| d.zone[i] != HALO).collect(),
            Some(boxes) => {
                // The particles binned in the cells over each box (widened by how far any has
                // moved since), then those inside it; in particle order, each once.
                let margin = DVec3::splat(cpu.drift.min(1e30));
                let finite = |v: DVec3| v.clamp(DVec3::splat(-1e30), DVec3::splat(1e30));
                // Across a periodic seam a box's particles lie at the other end (positions are
                // wrapped into the period): the box is also taken shifted by a period there.
                let mut wrapped: Vec<(DVec3, DVec3)> = boxes.to_vec();
                if let Some(per) = cpu.grid.periodic_y() {
                    let shift = DVec3::new(0.0, per.length, 0.0);
                    for &(lo, hi) in boxes {
                        if lo.y < per.min || hi.y >= per.min + per.length {
                            wrapped.extend([(lo + shift, hi + shift), (lo - shift, hi - shift)]);
                        }
                    }
                }
                let mut picked = Vec::new();
                for (lo, hi) in &wrapped {
                    cpu.grid.for_each_in_box(finite(*lo - margin), finite(*hi + margin), |i| {
                        if d.zone[i] != HALO && p.pos[i].cmpge(*lo).all() && p.pos[i].cmple(*hi).all() {
                            picked.push(i);
                        }
                    });
                }
                picked.sort_unstable();
                picked.dedup();
                picked
            }
        };
        for i in picked {
            put_record(&mut w, p, i, cpu.grid.cell[i]);
        }
        let size = d.comm.size();
        let mut out = vec![Vec::new(); size];
        out[0] = w.0;
        let got = d.exchange(out);
        // The counts in one reduction: particles out by kind, then the unreached walls.
        let r = st.removed;
        let counts = all_sum(&*d.comm, &[r[0], r[1], r[2], r[3], unreached as u64]);
        if d.rank() != 0 {
            return Gathered::Elsewhere;
        }
        let mut whole = Particles::default();
        let mut cells = Vec::new();
        for bytes in &got {
            let mut r = Reader::new(bytes);
            while !r.done() {
                get_record(&mut r, &mut whole, &mut cells);
            }
        }
        let mut order: Vec<u32> = (0..whole.len() as u32).collect();
        order.sort_unstable_by_key(|&i| (cells[i as usize], whole.id[i as usize]));
        whole.select(&order);
        take_in_order(&mut cells, &order);
        // In (cell, id) order, so the cells fit.
        let mut grid = cpu.grid.over(&cells).unwrap_or_default();
        grid.refresh_positions(&whole.pos);
        let mut view = Cpu::new(grid, cpu.slip.clone());
        view.drift = cpu.drift;
        Gathered::Here {
            particles: whole,
            removed: [counts[0], counts[1], counts[2], counts[3]],
            unreached: counts[4] as usize,
            cpu: Box::new(view),
        }
    }

    fn grid(&self) -> &CellGrid {
        &self.cpu.grid
    }

    fn set_filter(&mut self, f: Filter) -> Filter {
        self.cpu.grid.set_filter(f)
    }

    fn drift(&self) -> f64 {
        self.cpu.drift
    }

    fn grid_state(&self) -> GridState {
        GridState { cells: self.cpu.grid.cell.clone(), drift: self.cpu.drift }
    }

    fn slip(&self) -> Option<&crate::slip::Slip> {
        self.cpu.slip.as_ref()
    }

    fn work_bytes(&self) -> f64 {
        self.cpu.work_bytes()
    }

    fn rank(&self) -> (usize, usize) {
        (self.dist.rank(), self.dist.comm.size())
    }

    fn comm_stats(&self, _: &State) -> CommStats {
        let d = &self.dist;
        CommStats {
            rank: d.rank(),
            ranks: d.comm.size(),
            slab_axis: d.axis,
            owned: d.zone.iter().filter(|&&z| z != HALO).count(),
            halo: d.zone.iter().filter(|&&z| z == HALO).count(),
            interior: d.zone.iter().filter(|&&z| z == INTERIOR).count(),
            bytes_sent: d.bytes_sent,
            seconds: d.comm_time.as_secs_f64(),
        }
    }

    fn split(self: Box<Self>, _: &mut State, _: &Parameters, _: Arc<dyn Comm>) -> Result<Box<dyn Backend>, SetupError> {
        Ok(self)
    }
}
