//! The CPU backend: the neighbour grid, the work arrays and the operator passes (SIMD
//! neighbour filters chosen at run time) over the particles of one process. A split run's
//! [`Split`](crate::split::Split) runs the same passes over its slab and halo, a [`Zones`]
//! subset at a time.

use std::sync::atomic::{AtomicU8, Ordering};
use std::sync::Arc;

use glam::DVec3;
use rayon::prelude::*;

use crate::backend::{Backend, BodyTerm, Gathered, Setup, State};
use crate::collision::collide;
use crate::domain::{Comm, Zones};
use crate::neighbours::{CellGrid, Filter, OUTSIDE};
use crate::number_density::number_density_and_pressure;
use crate::params::{Parameters, WallPressure};
use crate::particles::{take_in_order, take_in_order_through, Kind};
use crate::pressure_gradient::correct_velocity;
use crate::rigid_body::TangentialSpring;
use crate::simulation::{CommStats, GridState, SetupError};
use crate::viscosity::{predict_velocity, CHUNK};
use crate::wall_pressure::{extrapolate, OneRank, Ranks, NOT_NEEDED};

/// The CPU machinery of one process (or of one rank, inside a split backend).
#[derive(Default)]
pub struct Cpu {
    pub(crate) grid: CellGrid,
    /// The velocities a pass computes (swapped in or applied by the next stage).
    pub(crate) next_vel: Vec<DVec3>,
    /// Upper bound of how far any particle has moved since the grid was built.
    pub(crate) drift: f64,
    /// Per particle, whether its extrapolated wall pressure is needed or set (see
    /// [`crate::wall_pressure`]).
    pub(crate) status: Vec<AtomicU8>,
    /// Wall normals for free-slip walls (fixed walls do not move, so a resumed run makes the
    /// same ones).
    pub(crate) slip: Option<crate::slip::Slip>,
    /// The packing correction's sums S of each fluid particle (empty when the correction is
    /// off; see [`crate::pressure_gradient`]).
    pub(crate) packing: Vec<crate::number_density::PackedSum>,
}

impl Cpu {
    /// The backend for `grid` (not yet built over the particles: see [`start`](Self::start)).
    pub(crate) fn new(grid: CellGrid, slip: Option<crate::slip::Slip>) -> Cpu {
        Cpu { grid, drift: f64::INFINITY, slip, ..Cpu::default() }
    }

    /// Builds the grid over `st`'s particles, or takes `saved` where it fits them (a resumed
    /// run), then the first number densities and pressures.
    pub(crate) fn start(&mut self, st: &mut State, setup: Setup<'_>, saved: Option<GridState>) -> usize {
        match saved {
            Some(g)
                if g.cells.len() == st.particles.len()
                    && g.drift.is_finite()
                    && self.grid.restore(&g.cells)
                    && self.grid.ids_ordered(&st.particles.id) =>
            {
                let kind = &st.particles.kind;
                self.grid.mark_blocks(|i| kind[i].moves_freely());
                self.next_vel.resize(st.particles.len(), DVec3::ZERO);
                self.drift = g.drift;
            }
            _ => self.sort(st),
        }
        // The densities and pressures of the state as it is: density diffusion takes no step.
        self.grid.refresh_positions(&st.particles.pos);
        self.reset_status(st.particles.len(), setup.params.wall_pressure);
        self.densities(st, setup, Zones::ALL, false);
        self.extrapolate(st, setup, &mut OneRank)
    }

    /// Sorts the particles by cell (dropping those outside the domain) and rebuilds the grid.
    pub(crate) fn sort(&mut self, st: &mut State) {
        let n = st.particles.len();
        if self.grid.periodic_y().is_some() {
            let grid = &self.grid;
            st.particles.pos.par_iter_mut().for_each(|p| {
                if p.is_finite() {
                    *p = grid.wrap(*p);
                }
            });
        }
        let grid = &self.grid;
        let (pos, kind, group) = (&st.particles.pos, &st.particles.kind, &st.particles.group);
        // Fixed walls and dummies (not gates or paddles) never move: where the grid's cells are
        // those of the particles in their present order (after a sort, or a restored grid), a
        // fixed particle's cell is the one it had, and need not be computed again.
        let known = grid.cell.len() == n;
        // The rebuild's work arrays (the cells, the permutation, the scratch of the permuted
        // arrays) are allocated here and freed when it ends: they would otherwise be held
        // between rebuilds, 15 bytes per particle, for a pass every few steps.
        let mut cells = vec![0u32; n];
        cells.par_chunks_mut(4096).enumerate().for_each(|(c, chunk)| {
            for (k, cell) in chunk.iter_mut().enumerate() {
                let i = c * 4096 + k;
                let p = pos[i];
                *cell = if known && kind[i].is_fixed_boundary(group[i]) {
                    debug_assert_eq!(grid.cell[i], grid.cell_of(p), "a fixed wall particle moved");
                    grid.cell[i]
                } else if p.is_finite() {
                    grid.cell_of(p)
                } else {
                    OUTSIDE
                };
            }
        });
        for (c, k) in cells.iter().zip(&st.particles.kind) {
            if *c == OUTSIDE {
                st.removed[*k as usize] += 1;
            }
        }
        let mut perm = Vec::new();
        self.grid.sort(&cells, &st.particles.id, &mut perm);
        drop(cells);
        let p = &mut st.particles;
        take_in_order_through(&mut p.pos, &perm, &mut self.next_vel);
        take_in_order_through(&mut p.vel, &perm, &mut self.next_vel);
        take_in_order(&mut p.kind, &perm);
        take_in_order(&mut p.group, &perm);
        take_in_order(&mut p.id, &perm);
        let kept = perm.len();
        if !p.density_offset.is_empty() {
            take_in_order(&mut p.density_offset, &perm);
        }
        if !p.packing_average.is_empty() {
            take_in_order(&mut p.packing_average, &perm);
        }
        p.pressure.resize(kept, 0.0);
        p.number_density.resize(kept, 0.0);
        self.next_vel.resize(kept, DVec3::ZERO);
        let kind = &st.particles.kind;
        self.grid.mark_blocks(|i| kind[i].moves_freely());
        self.drift = 0.0;
    }

    /// Whether the grid must be rebuilt: some particle may have moved farther than the skin.
    pub(crate) fn stale(&self, params: &Parameters) -> bool {
        self.drift > params.skin * params.spacing
    }

    /// Viscosity and gravity, then the predictor velocity u* into `next_vel`, for `zones`.
    pub(crate) fn viscosity_pass(&mut self, st: &State, setup: Setup<'_>, zones: Zones<'_>) {
        let (params, reference) = (setup.params, setup.reference);
        let lambda_coeff = 2.0 * 3.0 / (reference.lambda0 * reference.n0);
        let p = &st.particles;
        let mass = setup.mass(&p.kind, &p.group);
        let fluid_mass = params.density * params.spacing.powi(3);
        let scale = |i: usize| fluid_mass / mass(i);
        predict_velocity(
            &self.grid,
            &p.pos,
            &p.vel,
            &p.kind,
            &p.group,
            &p.id,
            self.slip.as_ref(),
            params.re(),
            lambda_coeff,
            params.viscosity,
            params.artificial_viscosity * params.sound_speed * params.spacing,
            params.gravity,
            params.dt,
            &scale,
            zones,
            &mut self.next_vel,
        );
    }

    /// The predictor: u = u*, r += u* dt. Returns the largest move of a particle that is not a
    /// halo copy in `zones`.
    pub(crate) fn predictor_move(&mut self, st: &mut State, dt: f64, zones: Zones<'_>) -> f64 {
        std::mem::swap(&mut st.particles.vel, &mut self.next_vel);
        let p = &mut st.particles;
        p.pos
            .par_chunks_mut(CHUNK)
            .zip(p.vel.par_chunks(CHUNK))
            .enumerate()
            .map(|(c, (pos, vel))| {
                let mut largest: f64 = 0.0;
                for k in 0..pos.len() {
                    let dr = vel[k] * dt;
                    pos[k] += dr;
                    if !zones.is_halo(c * CHUNK + k) {
                        largest = largest.max(dr.length());
                    }
                }
                largest
            })
            .reduce(|| 0.0, f64::max)
    }

    /// The collision's velocities into `next_vel`, for `zones`.
    pub(crate) fn collision_pass(&mut self, st: &State, setup: Setup<'_>, zones: Zones<'_>) {
        let p = &st.particles;
        let mass = setup.mass(&p.kind, &p.group);
        collide(
            &self.grid,
            &p.pos,
            &p.vel,
            &p.kind,
            &mass,
            setup.params.collision_distance * setup.params.spacing,
            setup.params.restitution,
            zones,
            &mut self.next_vel,
        );
    }

    /// Moves every particle by its velocity change (next - current) times dt, and swaps in the
    /// new velocities. Returns the largest move of a particle that is not a halo copy.
    pub(crate) fn apply_velocity_change(&mut self, st: &mut State, dt: f64, zones: Zones<'_>) -> f64 {
        let p = &mut st.particles;
        p.pos
            .par_chunks_mut(CHUNK)
            .zip(p.vel.par_chunks_mut(CHUNK))
            .zip(self.next_vel.par_chunks(CHUNK))
            .enumerate()
            .map(|(c, ((pos, vel), next))| {
                let mut largest: f64 = 0.0;
                for k in 0..pos.len() {
                    let dr = (next[k] - vel[k]) * dt;
                    pos[k] += dr;
                    vel[k] = next[k];
                    // Halo copies move by what their partial neighbourhoods gave; their owners' moves count.
                    if !zones.is_halo(c * CHUNK + k) {
                        largest = largest.max(dr.length());
                    }
                }
                largest
            })
            .reduce(|| 0.0, f64::max)
    }

    /// Clears the wall-pressure marks before the number density.
    pub(crate) fn reset_status(&mut self, n: usize, mode: WallPressure) {
        if mode == WallPressure::Extrapolated {
            if self.status.len() != n {
                self.status = (0..n).map(|_| AtomicU8::new(NOT_NEEDED)).collect();
            } else {
                self.status.par_iter().for_each(|s| s.store(NOT_NEEDED, Ordering::Relaxed));
            }
        }
    }

    /// Number densities and pressures of `zones`, in a time step.
    pub(crate) fn density_pass(&mut self, st: &mut State, setup: Setup<'_>, zones: Zones<'_>) {
        self.densities(st, setup, zones, true);
    }

    /// Number densities and pressures of `zones`; `step`: density diffusion takes its step
    /// (not at the start of a run, so that a resumed one continues as the uninterrupted one;
    /// with `fused_diffusion` the gradient's pass takes it).
    fn densities(&mut self, st: &mut State, setup: Setup<'_>, zones: Zones<'_>, step: bool) {
        self.summed_densities(st, setup, zones);
        if setup.params.density_diffusion > 0.0 {
            self.add_density_offsets(st, setup, zones);
            if setup.params.fused_diffusion {
                self.offset_pressures(st, setup, zones);
            } else {
                self.diffusion_step(st, setup, zones, step);
            }
        }
    }

    /// The summed number densities and their pressures of `zones` (no density diffusion).
    pub(crate) fn summed_densities(&mut self, st: &mut State, setup: Setup<'_>, zones: Zones<'_>) {
        let (params, p) = (setup.params, &mut st.particles);
        let packing = if params.packing_correction > 0.0 {
            self.packing.resize(p.len(), Default::default());
            Some(crate::number_density::Packing {
                sums: &mut self.packing,
                limit: packing_limit(setup),
                id: &p.id,
                slip: self.slip.as_ref(),
            })
        } else {
            None
        };
        number_density_and_pressure(
            &self.grid,
            &p.pos,
            &p.kind,
            &p.group,
            params.re(),
            setup.reference.n0,
            params.density,
            params.sound_speed,
            params.wall_pressure,
            &self.status,
            zones,
            packing,
            &mut p.number_density,
            &mut p.pressure,
        );
    }

    /// Density diffusion's offsets added to the summed densities of the fluid of `zones`. The
    /// first step's summed densities set the offsets; a resumed run has its own.
    pub(crate) fn add_density_offsets(&mut self, st: &mut State, setup: Setup<'_>, zones: Zones<'_>) {
        let p = &mut st.particles;
        let fresh = p.density_offset.is_empty();
        p.density_offset.resize(p.len(), 0.0);
        crate::number_density::add_density_offsets(&p.kind, setup.reference.n0, fresh, zones, &mut p.number_density, &mut p.density_offset);
    }

    /// Density diffusion's step for the fluid of `zones` (`step` false: the pressures of the
    /// densities as they are), once every neighbour's density holds its offset.
    pub(crate) fn diffusion_step(&mut self, st: &mut State, setup: Setup<'_>, zones: Zones<'_>, step: bool) {
        let (params, p) = (setup.params, &mut st.particles);
        crate::number_density::diffusion_step(
            &self.grid,
            &p.pos,
            &p.kind,
            params.re(),
            setup.reference.n0,
            setup.reference.lambda0,
            params.density,
            params.sound_speed,
            params.gravity,
            params.density_diffusion,
            params.dt,
            step,
            zones,
            &mut p.number_density,
            &mut p.density_offset,
            &mut p.pressure,
        );
    }

    /// The pressures of the fluid of `zones` from their densities with offsets (with
    /// `fused_diffusion`).
    pub(crate) fn offset_pressures(&mut self, st: &mut State, setup: Setup<'_>, zones: Zones<'_>) {
        let (params, p) = (setup.params, &mut st.particles);
        crate::number_density::offset_pressures(
            &p.kind,
            setup.reference.n0,
            params.density,
            params.sound_speed,
            zones,
            &p.number_density,
            &mut p.pressure,
        );
    }

    /// The walls', dummies' and bodies' extrapolated pressures (under `Extrapolated`); how many
    /// were left unreached over the ranks.
    pub(crate) fn extrapolate(&mut self, st: &mut State, setup: Setup<'_>, ranks: &mut (impl Ranks + Sync)) -> usize {
        let params = setup.params;
        if params.wall_pressure != WallPressure::Extrapolated {
            return 0;
        }
        let p = &mut st.particles;
        extrapolate(
            &self.grid,
            &p.pos,
            &p.kind,
            &self.status,
            params.density,
            params.gravity,
            params.re(),
            &mut p.number_density,
            &mut p.pressure,
            ranks,
        )
    }

    /// The corrected velocities into `next_vel`, for `zones`.
    /// The pressure gradient and the corrector's velocities of `zones` into `next_vel`; with
    /// `fused_diffusion`, density diffusion's step of the fluid's offsets too (from this step's
    /// densities).
    pub(crate) fn gradient_pass(&mut self, st: &mut State, setup: Setup<'_>, zones: Zones<'_>) {
        let params = setup.params;
        let cell = params.spacing.powi(3);
        let p = &mut st.particles;
        // The density pass sized the offsets (`add_density_offsets`).
        let diffusion = crate::number_density::Diffusion::of(params, setup.reference, &p.number_density);
        let mass = setup.mass(&p.kind, &p.group);
        let density = |i: usize| mass(i) / cell;
        // The packing correction's running averages start at 0 (a resumed run has its own).
        let average = if params.packing_correction > 0.0 && params.packing_time > 0.0 {
            p.packing_average.resize(p.len(), [0.0; 3]);
            Some(crate::pressure_gradient::RunningAverage::new(&mut p.packing_average, params.dt, params.packing_time))
        } else {
            None
        };
        correct_velocity(
            &self.grid,
            &p.pos,
            &p.vel,
            &p.kind,
            &p.group,
            &p.id,
            self.slip.as_ref(),
            &p.pressure,
            &density,
            params.re(),
            setup.reference.n0_grad,
            params.density * params.sound_speed * params.sound_speed,
            params.gradient,
            params.wall_pressure,
            &self.status,
            params.dt,
            zones,
            (params.packing_correction > 0.0).then(|| (&self.packing[..], packing_limit(setup) / crate::number_density::PackedSum::STEPS)),
            average,
            diffusion,
            &mut p.density_offset,
            &mut self.next_vel,
        );
    }

    /// Bytes of the work arrays.
    pub(crate) fn work_bytes(&self) -> f64 {
        let per = |cap: usize, size: usize| (cap * size) as f64;
        per(self.next_vel.capacity(), 24) + per(self.status.capacity(), 1) + per(self.packing.capacity(), 6) + self.grid.heap_bytes() as f64
    }
}

/// The packing correction's cut-off on `|S_i|` (1 / m): `packing_correction n0_grad / (d l0)`.
fn packing_limit(setup: Setup<'_>) -> f64 {
    setup.params.packing_correction * setup.reference.n0_grad / (3.0 * setup.params.spacing)
}

impl Backend for Cpu {
    fn rebuild_if_needed(&mut self, st: &mut State, setup: Setup<'_>) -> bool {
        if !self.stale(setup.params) {
            return false;
        }
        self.sort(st);
        true
    }

    fn viscosity(&mut self, st: &mut State, setup: Setup<'_>, _fresh: bool) {
        self.grid.refresh_positions(&st.particles.pos);
        self.viscosity_pass(st, setup, Zones::ALL);
    }

    fn predictor(&mut self, st: &mut State, setup: Setup<'_>) {
        self.drift += self.predictor_move(st, setup.params.dt, Zones::ALL);
    }

    fn collision(&mut self, st: &mut State, setup: Setup<'_>, _fresh: bool) {
        self.grid.refresh_positions(&st.particles.pos);
        self.collision_pass(st, setup, Zones::ALL);
        self.drift += self.apply_velocity_change(st, setup.params.dt, Zones::ALL);
    }

    fn density_pressure(&mut self, st: &mut State, setup: Setup<'_>, _fresh: bool) -> usize {
        self.grid.refresh_positions(&st.particles.pos);
        self.reset_status(st.particles.len(), setup.params.wall_pressure);
        self.density_pass(st, setup, Zones::ALL);
        self.extrapolate(st, setup, &mut OneRank)
    }

    fn gradient(&mut self, st: &mut State, setup: Setup<'_>) {
        self.gradient_pass(st, setup, Zones::ALL);
    }

    fn corrector(&mut self, st: &mut State, setup: Setup<'_>) {
        self.drift += self.apply_velocity_change(st, setup.params.dt, Zones::ALL);
    }

    fn moved(&mut self, local: f64) {
        self.drift += local;
    }

    fn zones(&self) -> Zones<'_> {
        Zones::ALL
    }

    fn body_terms(&mut self, terms: Vec<BodyTerm>) -> Vec<(u16, DVec3, DVec3)> {
        terms.into_iter().map(|t| t.2).collect()
    }

    fn springs(&mut self, springs: Vec<Vec<TangentialSpring>>) -> Vec<Vec<TangentialSpring>> {
        springs
    }

    fn worst_particle(&mut self, st: &State, local: Option<(f64, usize)>) -> Option<(f64, u32, Kind)> {
        local.map(|(s, i)| (s, st.particles.id[i], st.particles.kind[i]))
    }

    fn gather(&mut self, _: &State, _: Option<&[(DVec3, DVec3)]>, _: usize) -> Gathered {
        Gathered::Whole
    }

    fn grid(&self) -> &CellGrid {
        &self.grid
    }

    fn set_filter(&mut self, f: Filter) -> Filter {
        self.grid.set_filter(f)
    }

    fn drift(&self) -> f64 {
        self.drift
    }

    fn grid_state(&self) -> GridState {
        GridState { cells: self.grid.cell.clone(), drift: self.drift }
    }

    fn slip(&self) -> Option<&crate::slip::Slip> {
        self.slip.as_ref()
    }

    fn work_bytes(&self) -> f64 {
        Cpu::work_bytes(self)
    }

    fn rank(&self) -> (usize, usize) {
        (0, 1)
    }

    fn comm_stats(&self, st: &State) -> CommStats {
        let n = st.particles.len();
        CommStats { rank: 0, ranks: 1, owned: n, interior: n, ..CommStats::default() }
    }

    fn split(self: Box<Self>, st: &mut State, params: &Parameters, comm: Arc<dyn Comm>) -> Result<Box<dyn Backend>, SetupError> {
        if comm.size() <= 1 {
            return Ok(self);
        }
        Ok(Box::new(crate::split::Split::new(*self, st, params, comm)?))
    }
}
