//! The E-MPS time step (METHOD.md section 5) and the simulation state.

use std::sync::atomic::{AtomicU8, Ordering};
use std::time::{Duration, Instant};

use glam::DVec3;
use rayon::prelude::*;
use thiserror::Error;

use crate::collision::collide;
use crate::gate::Motion;
use crate::kernel::ReferenceValues;
use crate::neighbours::{CellGrid, OUTSIDE};
use crate::number_density::number_density_and_pressure;
use crate::params::{ParameterError, Parameters, WallPressure};
use crate::particles::{Kind, Particles};
use crate::pressure_gradient::correct_velocity;
use crate::rigid_body::{contact_force, spring_dashpot, ContactModel, RigidBody, TangentialSpring, PLANE};
use crate::viscosity::{predict_velocity, CHUNK};
use crate::wall_pressure::{extrapolate, OneRank, NOT_NEEDED};

mod distributed;
use crate::domain::{Zones, EDGE, HALO, INTERIOR};
pub use distributed::CommStats;
use distributed::{POS, PRESSURE, STATUS, VEL};

/// Wall-clock time spent in each stage since the simulation was made.
#[derive(Clone, Copy, Debug, Default, serde::Serialize)]
pub struct StageTimers {
    pub sort: Duration,
    pub viscosity: Duration,
    pub collision: Duration,
    pub density: Duration,
    pub gradient: Duration,
    pub update: Duration,
    pub bodies: Duration,
}

impl StageTimers {
    pub fn total(&self) -> Duration {
        self.sort + self.viscosity + self.collision + self.density + self.gradient + self.update + self.bodies
    }

    pub fn stages(&self) -> [(&'static str, Duration); 7] {
        [
            ("sort", self.sort),
            ("viscosity", self.viscosity),
            ("collision", self.collision),
            ("density", self.density),
            ("gradient", self.gradient),
            ("update", self.update),
            ("bodies", self.bodies),
        ]
    }
}

/// Why a step could not be completed.
#[non_exhaustive]
#[derive(Debug, Error, PartialEq)]
pub enum StepError {
    #[error("blow-up at t = {time:.6} s (step {step}): particle {id} ({kind}) has speed {speed:.3e} m/s, beyond {limit:.3e} m/s (10 x u_max); reduce dt or check the set-up")]
    BlowUp { time: f64, step: u64, id: u32, kind: &'static str, speed: f64, limit: f64 },
    #[error("blow-up at t = {time:.6} s (step {step}): particle {id} ({kind}) has a non-finite position or velocity")]
    NotFinite { time: f64, step: u64, id: u32, kind: &'static str },
}

#[non_exhaustive]
#[derive(Debug, Error, PartialEq)]
pub enum SetupError {
    #[error(transparent)]
    Parameters(#[from] ParameterError),
    #[error("particle arrays have different lengths")]
    Inconsistent,
    #[error("wall particle {id} of group {group} refers to moving wall {group} but only {gates} gates and paddles are defined")]
    NoSuchGate { id: u32, group: u16, gates: usize },
    #[error("collision_distance + 2 skin exceeds the neighbour cell size; lower cells_per_reach or the collision distance")]
    CollisionReach,
    #[error("rigid particle {id} refers to body {group}, which does not hold it")]
    NoSuchBody { id: u32, group: u16 },
    #[error("the grid would have {cells:.3e} cells; the domain is too large for the spacing")]
    GridTooLarge { cells: f64 },
    #[error("a periodic y axis {width:.4} m wide is narrower than three search reaches ({need:.4} m): a particle would meet another's images twice")]
    PeriodicTooNarrow { width: f64, need: f64 },
    #[error("rigid bodies are not supported with a periodic axis yet")]
    PeriodicBodies,
    #[error("{ranks} ranks for a tank {columns} neighbour cells long (along its slab axis, the longer of x and y): every rank needs a slab of at least one cell; run on at most {columns} ranks")]
    TooManyRanks { ranks: usize, columns: usize },
}

/// Diagnostics of the current state.
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize)]
pub struct Diagnostics {
    pub time: f64,
    pub step: u64,
    /// Kinetic energy of the fluid (J).
    pub kinetic_energy: f64,
    /// Potential energy of the fluid, m g . (-r) (J).
    pub potential_energy: f64,
    /// Largest fluid speed (m/s).
    pub max_speed: f64,
    /// Largest pressure (Pa).
    pub max_pressure: f64,
    /// Fluid particles taken out of the computation so far.
    pub fluid_out: u64,
    /// All particles taken out so far.
    pub particles_out: u64,
}

/// The neighbour grid as last built: with the particle arrays, what a restarted run needs to
/// continue bitwise (the grid is rebuilt only when particles may have moved farther than the
/// skin, so the particle order depends on when it last was).
#[derive(Clone, Debug, PartialEq)]
pub struct GridState {
    /// The cell of each particle when the grid was built (in particle order, non-decreasing).
    pub cells: Vec<u32>,
    /// Bound on how far any particle has moved since (m).
    pub drift: f64,
}

/// Work arrays of the grid rebuild (their contents mean nothing between rebuilds).
#[derive(Default)]
struct Scratch {
    /// The cell of each particle, before the sort.
    cells: Vec<u32>,
    /// New index -> old index.
    permutation: Vec<u32>,
    kind: Vec<Kind>,
    u16: Vec<u16>,
    u32: Vec<u32>,
}

/// The state and the stepping machinery.
pub struct Simulation {
    pub params: Parameters,
    pub reference: ReferenceValues,
    pub particles: Particles,
    /// Walls with a prescribed motion (gates, wave makers); wall particle group g > 0 moves
    /// with entry g - 1.
    pub moving: Vec<Motion>,
    /// Zones where the fluid's velocity is relaxed (wave absorption at a flume's far end).
    pub damping: Vec<crate::damping::Damping>,
    /// Density of each rigid body (kg/m^3), indexed by group - 1 of its particles.
    pub body_density: Vec<f64>,
    /// The rigid bodies; particle group g > 0 of kind Rigid belongs to body g - 1.
    pub bodies: Vec<RigidBody>,
    /// The tank's interior: bodies touch its floor and sides as planes (the particle centre rests
    /// l0 / 2 from the face), not as the bumps of its wall particles.
    pub tank: Option<crate::scene::Box3>,
    /// Steps done.
    pub step: u64,
    /// Particles taken out of the computation, by kind.
    pub removed: [u64; 4],
    pub timers: StageTimers,
    /// Grid rebuilds (sorts by cell) within a step, after the predictor or the collision moved
    /// particles past the skin.
    pub extra_sorts: u64,
    /// Grid rebuilds at the start of a step. The grid is rebuilt only when some particle may
    /// have moved farther than the skin since the last rebuild, not every step.
    pub sorts: u64,
    grid: CellGrid,
    next_vel: Vec<DVec3>,
    scratch: Scratch,
    /// Upper bound of how far any particle has moved since the grid was built.
    drift: f64,
    /// Per particle, whether its extrapolated wall pressure is needed or set (see
    /// [`crate::wall_pressure`]).
    status: Vec<AtomicU8>,
    /// Boundary particles that needed an extrapolated pressure and got none at the last step.
    pub unreached: usize,
    /// Wall normals for free-slip walls (fixed walls do not move, so a resumed run makes the
    /// same ones).
    slip: Option<crate::slip::Slip>,
    /// This rank's part of a split simulation (None on one process).
    dist: Option<distributed::Dist>,
}

impl Simulation {
    pub fn new(params: Parameters, particles: Particles, gates: Vec<Motion>, bodies: Vec<RigidBody>) -> Result<Simulation, SetupError> {
        Simulation::resume(params, particles, gates, bodies, None)
    }

    /// Like [`new`](Self::new), continuing with a saved grid (from [`grid_state`](Self::grid_state)
    /// of the run that saved `particles`); a grid that does not fit the particles, or whose cells do not
    /// hold their particles in id order (checkpoints of versions that sorted otherwise), is rebuilt.
    pub fn resume(
        params: Parameters,
        particles: Particles,
        gates: Vec<Motion>,
        bodies: Vec<RigidBody>,
        saved_grid: Option<GridState>,
    ) -> Result<Simulation, SetupError> {
        let body_density: Vec<f64> = bodies.iter().map(|b| b.density).collect();
        params.validate()?;
        let n = particles.len();
        if [
            particles.vel.len(),
            particles.kind.len(),
            particles.group.len(),
            particles.id.len(),
            particles.pressure.len(),
            particles.number_density.len(),
        ]
        .iter()
        .any(|&l| l != n)
        {
            return Err(SetupError::Inconsistent);
        }
        for i in 0..n {
            let g = particles.group[i];
            if g > 0 && matches!(particles.kind[i], Kind::Wall | Kind::Dummy) && g as usize > gates.len() {
                return Err(SetupError::NoSuchGate { id: particles.id[i], group: g, gates: gates.len() });
            }
            if particles.kind[i] == Kind::Rigid {
                let ok = g > 0 && (g as usize) <= bodies.len() && {
                    let b = &bodies[g as usize - 1];
                    particles.id[i] >= b.first_id && ((particles.id[i] - b.first_id) as usize) < b.offsets.len()
                };
                if !ok {
                    return Err(SetupError::NoSuchBody { id: particles.id[i], group: g });
                }
            }
        }
        let reach = params.search_reach();
        // The collision scan covers one cell around a particle's cell.
        let finest = *params.cells_per_reach.iter().max().unwrap_or(&1) as f64;
        if (params.collision_distance + 2.0 * params.skin) * params.spacing > reach / finest {
            return Err(SetupError::CollisionReach);
        }
        let m = params.cells_per_reach.map(|m| m.max(1) as f64);
        let cell_size = DVec3::new(reach / m[0], reach / m[1], reach / m[2]);
        let cells = ((params.domain_max - params.domain_min) / cell_size + DVec3::splat(7.0)).to_array().iter().product::<f64>();
        if cells > 2e8 {
            return Err(SetupError::GridTooLarge { cells });
        }
        let reference = ReferenceValues::cubic_lattice(params.spacing, params.re());
        let mut particles = particles;
        for v in [&mut particles.pressure, &mut particles.number_density] {
            v.shrink_to_fit();
        }
        particles.pos.shrink_to_fit();
        particles.vel.shrink_to_fit();
        particles.kind.shrink_to_fit();
        particles.group.shrink_to_fit();
        particles.id.shrink_to_fit();
        let grid = if params.periodic_y {
            if !bodies.is_empty() {
                return Err(SetupError::PeriodicBodies);
            }
            CellGrid::new_periodic_y(params.domain_min, params.domain_max, reach, params.skin * params.spacing, params.cells_per_reach)
                .ok_or(SetupError::PeriodicTooNarrow { width: params.domain_max.y - params.domain_min.y, need: 3.0 * reach })?
        } else {
            CellGrid::new(params.domain_min, params.domain_max, reach, params.skin * params.spacing, params.cells_per_reach)
        };
        let mut sim = Simulation {
            params,
            reference,
            particles,
            moving: gates,
            damping: Vec::new(),
            body_density,
            bodies,
            tank: None,
            step: 0,
            removed: [0; 4],
            timers: StageTimers::default(),
            extra_sorts: 0,
            sorts: 0,
            grid,
            next_vel: Vec::new(),
            scratch: Scratch::default(),
            drift: f64::INFINITY,
            status: Vec::new(),
            unreached: 0,
            slip: None,
            dist: None,
        };
        if sim.params.wall_slip == crate::slip::WallSlip::Free {
            sim.slip = Some(crate::slip::Slip::new(&sim.particles, &sim.params));
        }
        match saved_grid {
            Some(g)
                if g.cells.len() == sim.particles.len()
                    && g.drift.is_finite()
                    && sim.grid.restore(&g.cells)
                    && sim.grid.ids_ordered(&sim.particles.id) =>
            {
                let kind = &sim.particles.kind;
                sim.grid.mark_blocks(|i| kind[i].moves_freely());
                sim.next_vel.resize(sim.particles.len(), DVec3::ZERO);
                sim.drift = g.drift;
            }
            _ => sim.sort(),
        }
        sim.grid.refresh_positions(&sim.particles.pos);
        sim.update_pressure(0);
        Ok(sim)
    }

    /// Uses the AVX-512 neighbour filter where the CPU has it (the default), or the SSE2 one.
    /// Results are bitwise the same either way; this exists to check that.
    pub fn set_wide_filter(&mut self, on: bool) {
        self.grid.set_wide_filter(on);
    }

    /// Whether the AVX-512 neighbour filter is in use.
    pub fn wide_filter(&self) -> bool {
        self.grid.wide_filter()
    }

    /// Uses the neighbour filter `f` where the CPU has it, else the best below it (results are
    /// bitwise the same with every filter). Returns the one in use.
    pub fn set_filter(&mut self, f: crate::neighbours::Filter) -> crate::neighbours::Filter {
        self.grid.set_filter(f)
    }

    /// The neighbour filter in use.
    pub fn filter(&self) -> crate::neighbours::Filter {
        self.grid.filter()
    }

    /// Calls `f(i)` for every particle within `radius` of `x` (the point query of the
    /// instruments), in a fixed order.
    pub fn for_each_near_point(&self, x: DVec3, radius: f64, f: impl FnMut(usize)) {
        let margin = if self.drift.is_finite() { self.drift } else { 0.0 };
        self.grid.for_each_near_point(x, radius, margin, &self.particles.pos, f);
    }

    /// Calls `f(i)` for every particle whose centre lies within `radius` of the vertical line
    /// through (x, y), from the bottom of the grid to its top, in a fixed order.
    pub fn for_each_in_column(&self, x: f64, y: f64, radius: f64, mut f: impl FnMut(usize)) {
        let margin = if self.drift.is_finite() { self.drift } else { 0.0 };
        let reach = radius + margin;
        let (lo, hi) = (self.params.domain_min, self.params.domain_max);
        let pos = &self.particles.pos;
        self.grid.for_each_in_box(DVec3::new(x - reach, y - reach, lo.z - reach), DVec3::new(x + reach, y + reach, hi.z + reach), |j| {
            let d = pos[j];
            if (d.x - x) * (d.x - x) + (d.y - y) * (d.y - y) < radius * radius {
                f(j);
            }
        });
    }

    /// The neighbour grid (its cells hold the particles as binned at the last rebuild).
    pub fn grid(&self) -> &CellGrid {
        &self.grid
    }

    /// The free-slip walls' normals (with `wall_slip = Free`).
    pub fn slip(&self) -> Option<&crate::slip::Slip> {
        self.slip.as_ref()
    }

    /// Bound on how far any particle has moved since the grid was last built (m).
    pub fn drift(&self) -> f64 {
        self.drift
    }

    /// The neighbour grid's state, for a checkpoint.
    pub fn grid_state(&self) -> GridState {
        GridState { cells: self.grid.cell.clone(), drift: self.drift }
    }

    /// Simulated time (s): steps times dt, so it never drifts.
    pub fn time(&self) -> f64 {
        self.step as f64 * self.params.dt
    }

    /// Bytes held per particle by the particle arrays and the solver's work arrays.
    pub fn bytes_per_particle(&self) -> f64 {
        let n = self.particles.len().max(1) as f64;
        let p = &self.particles;
        let per = |cap: usize, size: usize| (cap * size) as f64;
        let arrays = per(p.pos.capacity(), 24)
            + per(p.vel.capacity(), 24)
            + per(p.kind.capacity(), 1)
            + per(p.group.capacity(), 2)
            + per(p.id.capacity(), 4)
            + per(p.pressure.capacity(), 8)
            + per(p.number_density.capacity(), 8)
            + per(self.next_vel.capacity(), 24)
            + per(self.scratch.cells.capacity(), 4)
            + per(self.scratch.permutation.capacity(), 4)
            + per(self.scratch.kind.capacity(), 1)
            + per(self.scratch.u16.capacity(), 2)
            + per(self.scratch.u32.capacity(), 4)
            + per(self.status.capacity(), 1)
            + self.grid.heap_bytes() as f64;
        arrays / n
    }

    /// Sorts the particles by cell (dropping those outside the domain) and rebuilds the grid.
    fn sort(&mut self) {
        if self.dist.is_some() {
            self.sort_distributed();
            return;
        }
        let n = self.particles.len();
        if self.grid.periodic_y().is_some() {
            let grid = &self.grid;
            self.particles.pos.par_iter_mut().for_each(|p| {
                if p.is_finite() {
                    *p = grid.wrap(*p);
                }
            });
        }
        let grid = &self.grid;
        let pos = &self.particles.pos;
        self.scratch.cells.resize(n, 0);
        self.scratch.cells.par_chunks_mut(4096).enumerate().for_each(|(c, chunk)| {
            for (k, cell) in chunk.iter_mut().enumerate() {
                let p = pos[c * 4096 + k];
                *cell = if p.is_finite() { grid.cell_of(p) } else { OUTSIDE };
            }
        });
        for i in 0..n {
            if self.scratch.cells[i] == OUTSIDE {
                self.removed[self.particles.kind[i] as usize] += 1;
            }
        }
        self.grid.sort(&self.scratch.cells, &self.particles.id, &mut self.scratch.permutation);
        let perm = &self.scratch.permutation;
        let p = &mut self.particles;
        permute(&mut p.pos, perm, &mut self.next_vel);
        permute(&mut p.vel, perm, &mut self.next_vel);
        permute(&mut p.kind, perm, &mut self.scratch.kind);
        permute(&mut p.group, perm, &mut self.scratch.u16);
        permute(&mut p.id, perm, &mut self.scratch.u32);
        let kept = perm.len();
        p.pressure.resize(kept, 0.0);
        p.number_density.resize(kept, 0.0);
        self.next_vel.resize(kept, DVec3::ZERO);
        let kind = &self.particles.kind;
        self.grid.mark_blocks(|i| kind[i].moves_freely());
        self.drift = 0.0;
    }

    /// Rebuilds the grid if particles may have moved farther than the skin since it was built.
    /// Returns whether it did.
    fn rebuild_grid_if_needed(&mut self) -> bool {
        if self.drift <= self.params.skin * self.params.spacing {
            return false;
        }
        let t = Instant::now();
        self.sort();
        self.timers.sort += t.elapsed();
        true
    }

    /// A rebuild within a step (after the predictor or the collision moved particles).
    /// Returns whether it rebuilt (a split simulation's halo is then fresh).
    fn ensure_grid(&mut self) -> bool {
        let rebuilt = self.rebuild_grid_if_needed();
        if rebuilt {
            self.extra_sorts += 1;
        }
        rebuilt
    }

    /// Number density and pressure at the current positions, the halo's positions refreshed
    /// with `fields` (none: fresh) while the interior's densities are summed.
    fn update_pressure(&mut self, fields: u8) {
        let mode = self.params.wall_pressure;
        if mode == WallPressure::Extrapolated {
            let n = self.particles.len();
            if self.status.len() != n {
                self.status = (0..n).map(|_| AtomicU8::new(NOT_NEEDED)).collect();
            } else {
                self.status.par_iter().for_each(|s| s.store(NOT_NEEDED, Ordering::Relaxed));
            }
        }
        self.refresh_halo_during(fields, |s, zones| {
            let p = &mut s.particles;
            number_density_and_pressure(
                &s.grid,
                &p.pos,
                &p.kind,
                &p.group,
                s.params.re(),
                s.reference.n0,
                s.params.density,
                s.params.sound_speed,
                mode,
                &s.status,
                zones,
                &mut p.number_density,
                &mut p.pressure,
            );
        });
        let p = &mut self.particles;
        if let Some(d) = &mut self.dist {
            // Marks made here on other ranks' walls go home; then the halo gets the owners' values.
            if mode == WallPressure::Extrapolated {
                d.return_marks(&self.status);
            }
            d.refresh(p, &self.status, PRESSURE | STATUS);
        }
        if mode == WallPressure::Extrapolated {
            let (grid, status, params) = (&self.grid, &self.status, &self.params);
            let args = (grid, &p.pos, &p.kind, status, params.density, params.gravity, params.re());
            self.unreached = match &mut self.dist {
                Some(d) => extrapolate(args.0, args.1, args.2, args.3, args.4, args.5, args.6, &mut p.number_density, &mut p.pressure, d),
                None => extrapolate(
                    args.0,
                    args.1,
                    args.2,
                    args.3,
                    args.4,
                    args.5,
                    args.6,
                    &mut p.number_density,
                    &mut p.pressure,
                    &mut OneRank,
                ),
            };
        }
    }

    /// Moves every particle by its velocity change (new - old) times dt, and swaps in the new
    /// velocities. Returns the largest move.
    fn apply_velocity_change(&mut self) -> f64 {
        let dt = self.params.dt;
        let halo = self.dist.as_ref().map(|d| &d.halo[..]);
        let p = &mut self.particles;
        let largest = p
            .pos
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
                    if !halo.is_some_and(|h| h[c * CHUNK + k]) {
                        largest = largest.max(dr.length());
                    }
                }
                largest
            })
            .reduce(|| 0.0, f64::max);
        largest
    }

    /// One time step, in the order of METHOD.md section 5.
    pub fn advance(&mut self) -> Result<(), StepError> {
        let dt = self.params.dt;
        let t_start = self.time();

        // Sort by cell at r^n (and drop particles that left the domain) when some particle may
        // have moved farther than the skin since the last sort; the search reach covers the rest.
        let rebuilt = self.rebuild_grid_if_needed();
        if rebuilt {
            self.sorts += 1;
        }

        // Prescribed wall velocities: gates and paddles move, other walls rest. One pass over
        // the particles for all of them (a gate's velocity is the same for its whole plate).
        if !self.moving.is_empty() {
            let t_end = (self.step + 1) as f64 * dt;
            let gate_velocity: Vec<DVec3> = self
                .moving
                .iter()
                .map(|m| match m {
                    Motion::Gate(gate) => gate.velocity_at(t_start, dt),
                    Motion::Paddle(_) => DVec3::ZERO,
                })
                .collect();
            let moving = &self.moving;
            let p = &mut self.particles;
            let (pos, group, kind) = (&p.pos, &p.group, &p.kind);
            p.vel.par_chunks_mut(CHUNK).enumerate().for_each(|(c, chunk)| {
                for (k, v) in chunk.iter_mut().enumerate() {
                    let i = c * CHUNK + k;
                    let g = group[i] as usize;
                    if g == 0 || kind[i].moves_freely() {
                        continue;
                    }
                    *v = match &moving[g - 1] {
                        Motion::Gate(_) => gate_velocity[g - 1],
                        Motion::Paddle(paddle) => (paddle.carry(pos[i], t_start, t_end) - pos[i]) / dt,
                    };
                }
            });
        }

        // 1-2. Viscosity and gravity at r^n; predictor u* = u + a dt, r* = r + u* dt. The halo
        // copies take their owners' positions and velocities (gates' included) while the
        // interior's viscosity is summed. After a rebuild they hold them already: the rebuild
        // sent whole records, and a gate's or paddle's velocity above comes out the same on
        // every rank from the same position.
        let t = Instant::now();
        self.grid.refresh_positions(&self.particles.pos);
        self.refresh_halo_during(if rebuilt { 0 } else { POS | VEL }, |s, zones| s.viscosity_pass(zones));
        self.timers.viscosity += t.elapsed();

        // Contact forces on rigid bodies at r^n.
        let t = Instant::now();
        let contacts = self.body_contacts();
        self.timers.bodies += t.elapsed();

        let t = Instant::now();
        std::mem::swap(&mut self.particles.vel, &mut self.next_vel);
        let halo = self.dist.as_ref().map(|d| &d.halo[..]);
        let p = &mut self.particles;
        let moved = p
            .pos
            .par_chunks_mut(CHUNK)
            .zip(p.vel.par_chunks(CHUNK))
            .enumerate()
            .map(|(c, (pos, vel))| {
                let mut largest: f64 = 0.0;
                for k in 0..pos.len() {
                    let dr = vel[k] * dt;
                    pos[k] += dr;
                    if !halo.is_some_and(|h| h[c * CHUNK + k]) {
                        largest = largest.max(dr.length());
                    }
                }
                largest
            })
            .reduce(|| 0.0, f64::max);
        self.drift += self.global_max(moved);
        self.timers.viscosity += t.elapsed();

        // 3. Collision at r* (the halo refreshed while the interior collides).
        let rebuilt = self.ensure_grid();
        let t = Instant::now();
        self.grid.refresh_positions(&self.particles.pos);
        self.refresh_halo_during(if rebuilt { 0 } else { POS | VEL }, |s, zones| s.collision_pass(zones));
        let moved = self.apply_velocity_change();
        self.drift += self.global_max(moved);
        self.timers.collision += t.elapsed();

        // 4. Number density and pressure at the corrected r*: the passes up to the pressure
        // gradient read the halo's positions, not its velocities.
        let rebuilt = self.ensure_grid();
        let t = Instant::now();
        self.grid.refresh_positions(&self.particles.pos);
        self.update_pressure(if rebuilt { 0 } else { POS });
        self.timers.density += t.elapsed();

        // 5-6. Pressure gradient; corrector u = u* + a dt, r = r* + a dt^2.
        let t = Instant::now();
        {
            let cell = self.params.spacing.powi(3);
            let p = &self.particles;
            let mass = mass_fn(&self.params, &p.kind, &p.group, &self.body_density);
            let density = |i: usize| mass(i) / cell;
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
                self.params.re(),
                self.reference.n0_grad,
                self.params.gradient,
                self.params.wall_pressure,
                &self.status,
                dt,
                self.dist.as_ref().map_or(Zones::ALL, |d| Zones { zone: &d.zone, run: INTERIOR | EDGE | HALO }),
                &mut self.next_vel,
            );
        }
        self.timers.gradient += t.elapsed();
        let t = Instant::now();
        let moved = self.apply_velocity_change();
        self.drift += self.global_max(moved);
        if !self.damping.is_empty() {
            crate::damping::relax(&self.damping, &self.particles.pos, &self.particles.kind, dt, &mut self.particles.vel);
        }
        self.timers.update += t.elapsed();

        // Rigid bodies: fluid force from their particles' momentum change, then rigid motion.
        let t = Instant::now();
        self.move_bodies(&contacts);
        self.timers.bodies += t.elapsed();
        let t = Instant::now();
        self.step += 1;
        let check = self.check_blow_up();
        self.timers.update += t.elapsed();
        check
    }

    /// Viscosity and gravity, then the predictor velocity u* into `next_vel`, for `zones`.
    fn viscosity_pass(&mut self, zones: Zones<'_>) {
        let lambda_coeff = 2.0 * 3.0 / (self.reference.lambda0 * self.reference.n0);
        let p = &self.particles;
        let mass = mass_fn(&self.params, &p.kind, &p.group, &self.body_density);
        let fluid_mass = self.params.density * self.params.spacing.powi(3);
        let scale = |i: usize| fluid_mass / mass(i);
        predict_velocity(
            &self.grid,
            &p.pos,
            &p.vel,
            &p.kind,
            &p.group,
            &p.id,
            self.slip.as_ref(),
            self.params.re(),
            lambda_coeff,
            self.params.viscosity,
            self.params.gravity,
            self.params.dt,
            &scale,
            zones,
            &mut self.next_vel,
        );
    }

    /// The collision's velocities into `next_vel`, for `zones`.
    fn collision_pass(&mut self, zones: Zones<'_>) {
        let p = &self.particles;
        let mass = mass_fn(&self.params, &p.kind, &p.group, &self.body_density);
        collide(
            &self.grid,
            &p.pos,
            &p.vel,
            &p.kind,
            &mass,
            self.params.collision_distance * self.params.spacing,
            self.params.restitution,
            zones,
            &mut self.next_vel,
        );
    }

    /// Contact force and torque (about the centre of mass) on each body, from spring-dashpot
    /// contacts of its particles with walls, dummies and other bodies' particles within l0, and
    /// with the tank's faces; each body's tangential springs are advanced to this step.
    fn body_contacts(&mut self) -> Vec<(DVec3, DVec3)> {
        let mut out = vec![(DVec3::ZERO, DVec3::ZERO); self.bodies.len()];
        if self.bodies.is_empty() {
            return out;
        }
        let p = &self.particles;
        let l0 = self.params.spacing;
        let dt = self.params.dt;
        let models: Vec<ContactModel> = self
            .bodies
            .iter()
            .map(|b| ContactModel::sized(b.mass, dt, (b.offsets.len() as f64).powf(2.0 / 3.0).ceil() as usize, b.friction, l0))
            .collect();
        let mut springs: Vec<Vec<TangentialSpring>> = vec![Vec::new(); self.bodies.len()];
        let mut terms = Vec::new();
        // Fixed order: particle index order after the sort (by cell, then id), neighbours in
        // grid order.
        for i in 0..p.len() {
            if p.kind[i] != Kind::Rigid || self.is_halo(i) {
                continue;
            }
            let b = p.group[i] as usize - 1;
            let (model, body) = (&models[b], &self.bodies[b]);
            let mut f = DVec3::ZERO;
            let in_tank_walls = |x: DVec3| self.tank.is_some_and(|t| !t.contains(x));
            let mut touch = |other: u32, force_and_stretch: Option<(DVec3, DVec3)>| {
                if let Some((force, stretch)) = force_and_stretch {
                    f += force;
                    springs[b].push(TangentialSpring { particle: p.id[i], other, stretch });
                }
            };
            self.grid.for_each_neighbour(i, &p.pos, l0 * l0, |j, d, _| {
                let other_body = p.kind[j] == Kind::Rigid && p.group[j] != p.group[i];
                let wall = matches!(p.kind[j], Kind::Wall | Kind::Dummy) && !(p.group[j] == 0 && in_tank_walls(p.pos[j]));
                if wall || other_body {
                    let stretch = body.stretch((p.id[i], p.id[j]));
                    touch(p.id[j], contact_force(model, d, p.vel[j] - p.vel[i], stretch, dt));
                }
            });
            if let Some(t) = &self.tank {
                let planes = [(t.min, DVec3::Z), (t.min, DVec3::X), (t.max, -DVec3::X), (t.min, DVec3::Y), (t.max, -DVec3::Y)];
                for (k, (point, normal)) in planes.into_iter().enumerate() {
                    // A particle touches a face when its centre is closer than l0 / 2 to it.
                    let gap = (p.pos[i] - point).dot(normal);
                    if gap < 0.5 * l0 {
                        let key = PLANE - k as u32;
                        let stretch = body.stretch((p.id[i], key));
                        touch(key, Some(spring_dashpot(model, 0.5 * l0 - gap, normal, p.vel[i], stretch, dt)));
                    }
                }
            }
            if f != DVec3::ZERO {
                terms.push((self.grid.cell[i], p.id[i], (b as u16, f, (p.pos[i] - self.bodies[b].position).cross(f))));
            }
        }
        for (b, f, torque) in self.body_terms(terms) {
            out[b as usize].0 += f;
            out[b as usize].1 += torque;
        }
        if let Some(d) = &mut self.dist {
            // Every rank gets every body's springs (each pair's key is unique, so the order
            // after the sort below is the one-process one).
            let terms =
                springs.iter().enumerate().flat_map(|(b, s)| s.iter().map(move |t| (t.particle, t.other, (b as u16, *t)))).collect();
            let gathered = d.in_global_order(
                terms,
                |w, (b, t)| {
                    w.u16(*b);
                    w.u32(t.particle);
                    w.u32(t.other);
                    w.vec3(t.stretch);
                },
                |r| (r.u16(), TangentialSpring { particle: r.u32(), other: r.u32(), stretch: r.vec3() }),
            );
            springs = vec![Vec::new(); self.bodies.len()];
            for (b, t) in gathered {
                springs[b as usize].push(t);
            }
        }
        for (body, mut s) in self.bodies.iter_mut().zip(springs) {
            s.sort_unstable_by_key(TangentialSpring::key);
            body.springs = s;
        }
        out
    }

    /// Turns each body's particle velocities after the fluid-like step into a force and torque,
    /// moves the body rigidly, and rebuilds its particles from the pose.
    fn move_bodies(&mut self, contacts: &[(DVec3, DVec3)]) {
        if self.bodies.is_empty() {
            return;
        }
        let dt = self.params.dt;
        let g = self.params.gravity;
        let cell = self.params.spacing.powi(3);
        let nb = self.bodies.len();
        let mut force = vec![DVec3::ZERO; nb];
        let mut torque = vec![DVec3::ZERO; nb];
        let mut terms = Vec::new();
        let p = &self.particles;
        for i in 0..p.len() {
            if p.kind[i] != Kind::Rigid || self.is_halo(i) {
                continue;
            }
            let b = p.group[i] as usize - 1;
            let body = &self.bodies[b];
            let k = (p.id[i] - body.first_id) as usize;
            let (r0, u0) = body.particle_state(k);
            // Momentum change less the particle's weight: what the fluid (and stabiliser) did.
            let f = body.density * cell * ((p.vel[i] - u0) / dt - g);
            terms.push((self.grid.cell[i], p.id[i], (b as u16, f, (r0 - body.position).cross(f))));
        }
        for (b, f, t) in self.body_terms(terms) {
            force[b as usize] += f;
            torque[b as usize] += t;
        }
        let p = &mut self.particles;
        for b in 0..nb {
            let body = &mut self.bodies[b];
            body.fluid_force = force[b];
            body.fluid_torque = torque[b];
            body.contact_force = contacts[b].0;
            body.contact_torque = contacts[b].1;
            body.integrate(force[b] + contacts[b].0, torque[b] + contacts[b].1, g, dt);
        }
        let mut moved: f64 = 0.0;
        let halo = self.dist.as_ref().map(|d| &d.halo[..]);
        for i in 0..p.len() {
            if p.kind[i] == Kind::Rigid {
                let body = &self.bodies[p.group[i] as usize - 1];
                let (r, u) = body.particle_state((p.id[i] - body.first_id) as usize);
                if !halo.is_some_and(|h| h[i]) {
                    moved = moved.max((r - p.pos[i]).length());
                }
                p.pos[i] = r;
                p.vel[i] = u;
            }
        }
        self.drift += self.global_max(moved);
    }

    /// Per-particle terms `(cell, id, (body, force, torque))` of the sums over bodies' particles,
    /// in the one-process order (by cell, then id) over all ranks.
    fn body_terms(&mut self, terms: Vec<(u32, u32, (u16, DVec3, DVec3))>) -> Vec<(u16, DVec3, DVec3)> {
        match &mut self.dist {
            None => terms.into_iter().map(|t| t.2).collect(),
            Some(d) => d.in_global_order(
                terms,
                |w, t| {
                    w.u16(t.0);
                    w.vec3(t.1);
                    w.vec3(t.2);
                },
                |r| (r.u16(), r.vec3(), r.vec3()),
            ),
        }
    }

    /// Stops on a non-finite value or a speed far beyond u_max.
    /// Over all ranks on a split simulation (halo copies left out): the fastest particle, the
    /// first in the one-process order among equals.
    fn check_blow_up(&mut self) -> Result<(), StepError> {
        let p = &self.particles;
        let limit = self.params.blow_up_factor * self.params.max_speed;
        let halo = self.dist.as_ref().map(|d| &d.halo[..]);
        let (worst, speed2) = p
            .vel
            .par_iter()
            .zip(p.pos.par_iter())
            .enumerate()
            .filter(|(i, _)| !halo.is_some_and(|h| h[*i]))
            .map(|(i, (v, x))| if v.is_finite() && x.is_finite() { (i, v.length_squared()) } else { (i, f64::INFINITY) })
            .reduce(|| (usize::MAX, -1.0), |a, b| if b.1 > a.1 || (b.1 == a.1 && b.0 < a.0) { b } else { a });
        let local = (worst != usize::MAX).then_some((speed2, worst));
        let Some((speed2, id, kind)) = self.worst_particle(local) else { return Ok(()) };
        let (time, step, kind) = (self.time(), self.step, kind.name());
        if !speed2.is_finite() {
            return Err(StepError::NotFinite { time, step, id, kind });
        }
        if speed2 > limit * limit {
            return Err(StepError::BlowUp { time, step, id, kind, speed: speed2.sqrt(), limit });
        }
        Ok(())
    }

    /// Energies, extremes and losses of the current state (of this rank's particles on a split
    /// simulation: take them from its [`gathered`](Self::gathered) view).
    pub fn diagnostics(&self) -> Diagnostics {
        let p = &self.particles;
        let m = self.params.density * self.params.spacing.powi(3);
        let g = self.params.gravity;
        // Fixed chunks summed in order: the same bits whatever the thread count.
        let parts: Vec<(f64, f64, f64)> = p
            .vel
            .par_chunks(4096)
            .zip(p.pos.par_chunks(4096))
            .zip(p.kind.par_chunks(4096))
            .map(|((v, x), k)| {
                let mut acc = (0.0, 0.0, 0.0f64);
                for i in 0..v.len() {
                    if k[i] == Kind::Fluid {
                        acc.0 += 0.5 * m * v[i].length_squared();
                        acc.1 += -m * g.dot(x[i]);
                        acc.2 = acc.2.max(v[i].length());
                    }
                }
                acc
            })
            .collect();
        let (ke, pe, vmax) = parts.iter().fold((0.0, 0.0, 0.0f64), |a, b| (a.0 + b.0, a.1 + b.1, a.2.max(b.2)));
        let pmax = p.pressure.par_iter().copied().reduce(|| 0.0, f64::max);
        Diagnostics {
            time: self.time(),
            step: self.step,
            kinetic_energy: ke,
            potential_energy: pe,
            max_speed: vmax,
            max_pressure: pmax,
            fluid_out: self.removed[Kind::Fluid as usize],
            particles_out: self.removed.iter().sum(),
        }
    }
}

/// Mass of particle i (kg): rho l0^3 with the fluid's or its body's density.
fn mass_fn<'a>(params: &Parameters, kind: &'a [Kind], group: &'a [u16], bodies: &'a [f64]) -> impl Fn(usize) -> f64 + Sync + 'a {
    let cell = params.spacing.powi(3);
    let rho0 = params.density;
    move |i| if kind[i] == Kind::Rigid { bodies[group[i] as usize - 1] * cell } else { rho0 * cell }
}

/// Reorders `v` by `perm` (new index -> old index) through `scratch`, dropping unlisted entries.
fn permute<T: Copy + Send + Sync>(v: &mut Vec<T>, perm: &[u32], scratch: &mut Vec<T>) {
    scratch.clear();
    scratch.par_extend(perm.par_iter().map(|&o| v[o as usize]));
    std::mem::swap(v, scratch);
}
