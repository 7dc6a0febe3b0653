//! The E-MPS time step (METHOD.md section 5): the stages in order over a [`State`], each run
//! by the simulation's [`Backend`], with the couplings (moving walls, rigid bodies, damping)
//! between them.

use std::sync::Arc;
use std::time::{Duration, Instant};

use glam::DVec3;
use rayon::prelude::*;
use thiserror::Error;

use crate::backend::{Backend, Gathered, Setup, State};
use crate::cpu::Cpu;
use crate::domain::Comm;
use crate::gate::Motion;
use crate::kernel::ReferenceValues;
use crate::neighbours::CellGrid;
use crate::params::{ParameterError, Parameters};
use crate::particles::{Kind, Particles};
use crate::rigid_body::{contact_force, spring_dashpot, ContactModel, RigidBody, TangentialSpring, PLANE};
use crate::viscosity::CHUNK;

pub use crate::split::CommStats;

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

/// The constants the stages read, borrowed from a simulation's fields (so the state and the
/// backend stay free to borrow mutably).
macro_rules! setup {
    ($s:ident) => {
        Setup { params: &$s.params, reference: &$s.reference, body_density: &$s.body_density }
    };
}

/// A simulation: the state, the case's constants and couplings, and the backend that runs the
/// stages.
pub struct Simulation {
    pub params: Parameters,
    pub reference: ReferenceValues,
    /// What the stages change and a checkpoint holds.
    pub state: State,
    /// Zones where the fluid's velocity is relaxed (wave absorption at a flume's far end).
    pub damping: Vec<crate::damping::Damping>,
    /// Density of each rigid body (kg/m^3), indexed by group - 1 of its particles.
    pub body_density: Vec<f64>,
    /// The tank's interior: bodies touch its floor and sides as planes (the particle centre rests
    /// l0 / 2 from the face), not as the bumps of its wall particles.
    pub tank: Option<crate::scene::Box3>,
    pub timers: StageTimers,
    /// Grid rebuilds (sorts by cell) within a step, after the predictor or the collision moved
    /// particles past the skin.
    pub extra_sorts: u64,
    /// Grid rebuilds at the start of a step. The grid is rebuilt only when some particle may
    /// have moved farther than the skin since the last rebuild, not every step.
    pub sorts: u64,
    /// Boundary particles that needed an extrapolated pressure and got none at the last step.
    pub unreached: usize,
    /// One process's CPU backend, or one rank's split backend after
    /// [`distribute`](Self::distribute).
    backend: Box<dyn Backend>,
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
            || !(particles.density_offset.is_empty() || particles.density_offset.len() == n)
            || !(particles.packing_average.is_empty() || particles.packing_average.len() == n)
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
        let slip = (params.wall_slip == crate::slip::WallSlip::Free).then(|| crate::slip::Slip::new(&particles, &params));
        let mut cpu = Cpu::new(grid, slip);
        let mut state = State { particles, bodies, moving: gates, step: 0, removed: [0; 4] };
        let unreached = cpu.start(&mut state, Setup { params: &params, reference: &reference, body_density: &body_density }, saved_grid);
        Ok(Simulation {
            params,
            reference,
            state,
            damping: Vec::new(),
            body_density,
            tank: None,
            timers: StageTimers::default(),
            extra_sorts: 0,
            sorts: 0,
            unreached,
            backend: Box::new(cpu),
        })
    }

    /// Uses the AVX-512 neighbour filter where the CPU has it (the default), or the SSE2 one.
    /// Results are bitwise the same either way; this exists to check that.
    pub fn set_wide_filter(&mut self, on: bool) {
        self.backend.set_filter(if on { crate::neighbours::Filter::Avx512 } else { crate::neighbours::Filter::Sse2 });
    }

    /// Whether the AVX-512 neighbour filter is in use.
    pub fn wide_filter(&self) -> bool {
        self.backend.grid().wide_filter()
    }

    /// Uses the neighbour filter `f` where the CPU has it, else the best below it (results are
    /// bitwise the same with every filter). Returns the one in use.
    pub fn set_filter(&mut self, f: crate::neighbours::Filter) -> crate::neighbours::Filter {
        self.backend.set_filter(f)
    }

    /// The neighbour filter in use.
    pub fn filter(&self) -> crate::neighbours::Filter {
        self.backend.grid().filter()
    }

    /// Calls `f(i, image)` for every particle within `radius` of `x` (the point query of the
    /// instruments), in a fixed order. `image` is i's position as seen from `x`: on a periodic y
    /// axis, shifted by a period where i lies across the seam; otherwise its own.
    pub fn for_each_near_point(&self, x: DVec3, radius: f64, f: impl FnMut(usize, DVec3)) {
        let drift = self.backend.drift();
        let margin = if drift.is_finite() { drift } else { 0.0 };
        self.backend.grid().for_each_near_point(x, radius, margin, &self.state.particles.pos, f);
    }

    /// Calls `f(i, image)` for every particle whose centre (its image, as in
    /// [`for_each_near_point`](Self::for_each_near_point)) lies within `radius` of the vertical
    /// line through (x, y), from the bottom of the grid to its top, in a fixed order.
    pub fn for_each_in_column(&self, x: f64, y: f64, radius: f64, mut f: impl FnMut(usize, DVec3)) {
        let drift = self.backend.drift();
        let margin = if drift.is_finite() { drift } else { 0.0 };
        let reach = radius + margin;
        let (lo, hi) = (self.params.domain_min, self.params.domain_max);
        let pos = &self.state.particles.pos;
        self.backend.grid().for_each_image_in_box(
            DVec3::new(x - reach, y - reach, lo.z - reach),
            DVec3::new(x + reach, y + reach, hi.z + reach),
            |j, shift| {
                let d = crate::neighbours::shifted_y(pos[j], shift);
                if (d.x - x) * (d.x - x) + (d.y - y) * (d.y - y) < radius * radius {
                    f(j, d);
                }
            },
        );
    }

    /// The neighbour grid (its cells hold the particles as binned at the last rebuild).
    pub fn grid(&self) -> &CellGrid {
        self.backend.grid()
    }

    /// The free-slip walls' normals (with `wall_slip = Free`).
    pub fn slip(&self) -> Option<&crate::slip::Slip> {
        self.backend.slip()
    }

    /// Bound on how far any particle has moved since the grid was last built (m).
    pub fn drift(&self) -> f64 {
        self.backend.drift()
    }

    /// The neighbour grid's state, for a checkpoint.
    pub fn grid_state(&self) -> GridState {
        self.backend.grid_state()
    }

    /// Simulated time (s): steps times dt, so it never drifts.
    pub fn time(&self) -> f64 {
        self.state.step as f64 * self.params.dt
    }

    /// Bytes held per particle by the particle arrays and the solver's work arrays.
    pub fn bytes_per_particle(&self) -> f64 {
        let p = &self.state.particles;
        let n = p.len().max(1) as f64;
        let per = |cap: usize, size: usize| (cap * size) as f64;
        let arrays = per(p.pos.capacity(), 24)
            + per(p.vel.capacity(), 24)
            + per(p.kind.capacity(), 1)
            + per(p.group.capacity(), 2)
            + per(p.id.capacity(), 4)
            + per(p.pressure.capacity(), 8)
            + per(p.number_density.capacity(), 8)
            + per(p.density_offset.capacity(), 8)
            + per(p.packing_average.capacity(), 12)
            + self.backend.work_bytes();
        arrays / n
    }

    /// One time step, in the order of METHOD.md section 5.
    pub fn advance(&mut self) -> Result<(), StepError> {
        let dt = self.params.dt;
        let t_start = self.time();

        // Sort by cell at r^n (and drop particles that left the domain) when some particle may
        // have moved farther than the skin since the last sort; the search reach covers the rest.
        let rebuilt = self.rebuild(false);

        // Prescribed wall velocities: gates and paddles move, other walls rest. One pass over
        // the particles for all of them (a gate's velocity is the same for its whole plate).
        if !self.state.moving.is_empty() {
            let t_end = (self.state.step + 1) as f64 * dt;
            let gate_velocity: Vec<DVec3> = self
                .state
                .moving
                .iter()
                .map(|m| match m {
                    Motion::Gate(gate) => gate.velocity_at(t_start, dt),
                    Motion::Paddle(_) => DVec3::ZERO,
                })
                .collect();
            let moving = &self.state.moving;
            let p = &mut self.state.particles;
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

        // 1. Viscosity and gravity at r^n.
        let t = Instant::now();
        self.backend.viscosity(&mut self.state, setup!(self), rebuilt);
        self.timers.viscosity += t.elapsed();

        // Contact forces on rigid bodies at r^n.
        let t = Instant::now();
        let contacts = self.body_contacts();
        self.timers.bodies += t.elapsed();

        // 2. Predictor u* = u + a dt, r* = r + u* dt.
        let t = Instant::now();
        self.backend.predictor(&mut self.state, setup!(self));
        self.timers.viscosity += t.elapsed();

        // 3. Collision at r*.
        let rebuilt = self.rebuild(true);
        let t = Instant::now();
        self.backend.collision(&mut self.state, setup!(self), rebuilt);
        self.timers.collision += t.elapsed();

        // 4. Number density and pressure at the corrected r*.
        let rebuilt = self.rebuild(true);
        let t = Instant::now();
        self.unreached = self.backend.density_pressure(&mut self.state, setup!(self), rebuilt);
        self.timers.density += t.elapsed();

        // 5-6. Pressure gradient; corrector u = u* + a dt, r = r* + a dt^2.
        let t = Instant::now();
        self.backend.gradient(&mut self.state, setup!(self));
        self.timers.gradient += t.elapsed();
        let t = Instant::now();
        self.backend.corrector(&mut self.state, setup!(self));
        if !self.damping.is_empty() {
            let p = &mut self.state.particles;
            crate::damping::relax(&self.damping, &p.pos, &p.kind, dt, &mut p.vel);
        }
        self.timers.update += t.elapsed();

        // Rigid bodies: fluid force from their particles' momentum change, then rigid motion.
        let t = Instant::now();
        self.move_bodies(&contacts);
        self.timers.bodies += t.elapsed();
        let t = Instant::now();
        self.state.step += 1;
        let check = self.check_blow_up();
        self.timers.update += t.elapsed();
        check
    }

    /// Rebuilds the grid if particles may have moved farther than the skin since it was built
    /// (`within`: inside a step, after the predictor or the collision moved particles). Returns
    /// whether it did (a split backend's halo is then fresh).
    fn rebuild(&mut self, within: bool) -> bool {
        let t = Instant::now();
        let rebuilt = self.backend.rebuild_if_needed(&mut self.state, setup!(self));
        if rebuilt {
            self.timers.sort += t.elapsed();
            if within {
                self.extra_sorts += 1;
            } else {
                self.sorts += 1;
            }
        }
        rebuilt
    }

    /// Contact force and torque (about the centre of mass) on each body, from spring-dashpot
    /// contacts of its particles with walls, dummies and other bodies' particles within l0, and
    /// with the tank's faces; each body's tangential springs are advanced to this step.
    fn body_contacts(&mut self) -> Vec<(DVec3, DVec3)> {
        let bodies = &self.state.bodies;
        let mut out = vec![(DVec3::ZERO, DVec3::ZERO); bodies.len()];
        if bodies.is_empty() {
            return out;
        }
        let p = &self.state.particles;
        let l0 = self.params.spacing;
        let dt = self.params.dt;
        let models: Vec<ContactModel> = bodies
            .iter()
            .map(|b| ContactModel::sized(b.mass, dt, (b.offsets.len() as f64).powf(2.0 / 3.0).ceil() as usize, b.friction, l0))
            .collect();
        let (grid, halo) = (self.backend.grid(), self.backend.zones());
        let tank = self.tank;
        // Each rigid particle's contacts in parallel, collected in particle index order (after
        // the sort: by cell, then id), its neighbours in grid order: the same sums and springs
        // whatever the thread count.
        let per_particle: Vec<(usize, DVec3, Vec<TangentialSpring>)> = (0..p.len())
            .into_par_iter()
            .with_min_len(CHUNK)
            .filter(|&i| p.kind[i] == Kind::Rigid && !halo.is_halo(i))
            .map(|i| {
                let b = p.group[i] as usize - 1;
                let (model, body) = (&models[b], &bodies[b]);
                let mut f = DVec3::ZERO;
                let mut springs = Vec::new();
                let in_tank_walls = |x: DVec3| tank.is_some_and(|t| !t.contains(x));
                let mut touch = |other: u32, force_and_stretch: Option<(DVec3, DVec3)>| {
                    if let Some((force, stretch)) = force_and_stretch {
                        f += force;
                        springs.push(TangentialSpring { particle: p.id[i], other, stretch });
                    }
                };
                grid.for_each_neighbour(i, &p.pos, l0 * l0, |j, d, _| {
                    let other_body = p.kind[j] == Kind::Rigid && p.group[j] != p.group[i];
                    let wall = matches!(p.kind[j], Kind::Wall | Kind::Dummy) && !(p.group[j] == 0 && in_tank_walls(p.pos[j]));
                    if wall || other_body {
                        let stretch = body.stretch((p.id[i], p.id[j]));
                        touch(p.id[j], contact_force(model, d, p.vel[j] - p.vel[i], stretch, dt));
                    }
                });
                if let Some(t) = &tank {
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
                (i, f, springs)
            })
            .filter(|(_, f, springs)| *f != DVec3::ZERO || !springs.is_empty())
            .collect();
        let mut springs: Vec<Vec<TangentialSpring>> = vec![Vec::new(); bodies.len()];
        let mut terms = Vec::new();
        for (i, f, s) in per_particle {
            let b = p.group[i] as usize - 1;
            springs[b].extend(s);
            if f != DVec3::ZERO {
                terms.push((grid.cell[i], p.id[i], (b as u16, f, (p.pos[i] - bodies[b].position).cross(f))));
            }
        }
        for (b, f, torque) in self.backend.body_terms(terms) {
            out[b as usize].0 += f;
            out[b as usize].1 += torque;
        }
        let springs = self.backend.springs(springs);
        for (body, mut s) in self.state.bodies.iter_mut().zip(springs) {
            s.sort_unstable_by_key(TangentialSpring::key);
            body.springs = s;
        }
        out
    }

    /// Turns each body's particle velocities after the fluid-like step into a force and torque,
    /// moves the body rigidly, and rebuilds its particles from the pose.
    fn move_bodies(&mut self, contacts: &[(DVec3, DVec3)]) {
        if self.state.bodies.is_empty() {
            return;
        }
        let dt = self.params.dt;
        let g = self.params.gravity;
        let nb = self.state.bodies.len();
        let mut force = vec![DVec3::ZERO; nb];
        let mut torque = vec![DVec3::ZERO; nb];
        let p = &self.state.particles;
        let (grid, halo) = (self.backend.grid(), self.backend.zones());
        let bodies = &self.state.bodies;
        // In parallel, collected in particle index order.
        let terms: Vec<_> = (0..p.len())
            .into_par_iter()
            .with_min_len(CHUNK)
            .filter(|&i| p.kind[i] == Kind::Rigid && !halo.is_halo(i))
            .map(|i| {
                let b = p.group[i] as usize - 1;
                let body = &bodies[b];
                let k = (p.id[i] - body.first_id) as usize;
                let (r0, u0) = body.particle_state(k);
                // Momentum change less the particle's weight: what the fluid (and stabiliser)
                // did, each particle carrying its share of the body's mass. With the mass of the
                // CAD solid, the particles then displace the solid's volume, not their voxels'
                // (a pressure gradient G gives -G M / rho_s = -G V): the buoyancy of the CAD
                // block.
                let f = body.mass / body.offsets.len() as f64 * ((p.vel[i] - u0) / dt - g);
                (grid.cell[i], p.id[i], (b as u16, f, (r0 - body.position).cross(f)))
            })
            .collect();
        for (b, f, t) in self.backend.body_terms(terms) {
            force[b as usize] += f;
            torque[b as usize] += t;
        }
        for b in 0..nb {
            let body = &mut self.state.bodies[b];
            body.fluid_force = force[b];
            body.fluid_torque = torque[b];
            body.contact_force = contacts[b].0;
            body.contact_torque = contacts[b].1;
            body.integrate(force[b] + contacts[b].0, torque[b] + contacts[b].1, g, dt);
        }
        self.place_body_particles();
    }

    /// Puts each body's particles where its pose says, with its rigid velocity.
    fn place_body_particles(&mut self) {
        let halo = self.backend.zones();
        let (p, bodies) = (&mut self.state.particles, &self.state.bodies);
        let (kind, group, id) = (&p.kind, &p.group, &p.id);
        // The largest move is a maximum: the same whatever the order it is taken in.
        let moved = p
            .pos
            .par_chunks_mut(CHUNK)
            .zip(p.vel.par_chunks_mut(CHUNK))
            .enumerate()
            .map(|(c, (pos, vel))| {
                let mut moved: f64 = 0.0;
                for (k, (x, v)) in pos.iter_mut().zip(vel.iter_mut()).enumerate() {
                    let i = c * CHUNK + k;
                    if kind[i] == Kind::Rigid {
                        let body = &bodies[group[i] as usize - 1];
                        let (r, u) = body.particle_state((id[i] - body.first_id) as usize);
                        if !halo.is_halo(i) {
                            moved = moved.max((r - *x).length());
                        }
                        *x = r;
                        *v = u;
                    }
                }
                moved
            })
            .reduce(|| 0.0, f64::max);
        self.backend.moved(moved);
    }

    /// Stops on a non-finite value or a speed far beyond u_max.
    /// Over all ranks on a split simulation (halo copies left out): the fastest particle, the
    /// first in the one-process order among equals.
    fn check_blow_up(&mut self) -> Result<(), StepError> {
        let p = &self.state.particles;
        let limit = self.params.blow_up_factor * self.params.max_speed;
        let halo = self.backend.zones();
        let (worst, speed2) = p
            .vel
            .par_iter()
            .zip(p.pos.par_iter())
            .enumerate()
            .filter(|(i, _)| !halo.is_halo(*i))
            .map(|(i, (v, x))| if v.is_finite() && x.is_finite() { (i, v.length_squared()) } else { (i, f64::INFINITY) })
            .reduce(|| (usize::MAX, -1.0), |a, b| if b.1 > a.1 || (b.1 == a.1 && b.0 < a.0) { b } else { a });
        let local = (worst != usize::MAX).then_some((speed2, worst));
        let Some((speed2, id, kind)) = self.backend.worst_particle(&self.state, local) else { return Ok(()) };
        let (time, step, kind) = (self.time(), self.state.step, kind.name());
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
        let p = &self.state.particles;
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
        let removed = self.state.removed;
        Diagnostics {
            time: self.time(),
            step: self.state.step,
            kinetic_energy: ke,
            potential_energy: pe,
            max_speed: vmax,
            max_pressure: pmax,
            fluid_out: removed[Kind::Fluid as usize],
            particles_out: removed.iter().sum(),
        }
    }

    /// Splits this simulation, made from the whole case on every rank, over the ranks of `comm`:
    /// each keeps its slab and the halo around it, and steps on the split backend. Collective.
    /// A single rank, or a simulation split already, changes nothing.
    pub fn distribute(&mut self, comm: Arc<dyn Comm>) -> Result<(), SetupError> {
        if comm.size() <= 1 || self.backend.rank().1 > 1 {
            return Ok(());
        }
        // Refused before the backend is taken apart (the only way the split can fail).
        Simulation::check_ranks(&self.params, comm.size())?;
        let one = std::mem::replace(&mut self.backend, Box::new(Cpu::default()));
        self.backend = one.split(&mut self.state, &self.params, comm)?;
        Ok(())
    }

    /// The axis a split run cuts into slabs: the longer of x and y (x where they are equal,
    /// and where y is periodic: a slab would then meet its own images across the seam).
    pub fn slab_axis(params: &Parameters) -> usize {
        let size = params.domain_max - params.domain_min;
        if !params.periodic_y && size.y > size.x {
            1
        } else {
            0
        }
    }

    /// How many columns of neighbour cells the grid of `params` has along its slab axis: the
    /// most ranks a split run can have (each slab is at least one column).
    pub fn slab_columns(params: &Parameters) -> usize {
        let reach = params.search_reach();
        CellGrid::unpadded_cells(params.domain_min, params.domain_max, reach, params.cells_per_reach)[Simulation::slab_axis(params)]
    }

    /// Refuses `ranks` ranks for the grid of `params` (before anything is built or written).
    pub fn check_ranks(params: &Parameters, ranks: usize) -> Result<(), SetupError> {
        let columns = Simulation::slab_columns(params);
        if ranks > columns {
            return Err(SetupError::TooManyRanks { ranks, columns });
        }
        Ok(())
    }

    /// Whether this simulation is split over ranks.
    pub fn is_distributed(&self) -> bool {
        self.backend.rank().1 > 1
    }

    /// This rank and the rank count (0 and 1 on one process).
    pub fn rank(&self) -> (usize, usize) {
        self.backend.rank()
    }

    /// Exchange traffic and time of this rank.
    pub fn comm_stats(&self) -> CommStats {
        self.backend.comm_stats(&self.state)
    }

    /// The whole state on rank 0 (None on the others), in the order one process would hold it,
    /// for output to observe: diagnostics, snapshots, instruments and checkpoints read it as they
    /// read an unsplit simulation. Collective; an unsplit simulation returns None (observe it
    /// directly).
    pub fn gathered(&mut self) -> Option<Simulation> {
        self.gathered_within(None)
    }

    /// Like [`gathered`](Self::gathered), with only the particles inside one of `boxes` (each
    /// `(lo, hi)`; None: all). The particles kept are in the one-process order, so what an
    /// instrument sums over them comes out bitwise as from the whole state, where the boxes hold
    /// everything it reads. Collective; every rank must pass the same boxes.
    pub fn gathered_within(&mut self, boxes: Option<&[(DVec3, DVec3)]>) -> Option<Simulation> {
        match self.backend.gather(&self.state, boxes, self.unreached) {
            Gathered::Whole | Gathered::Elsewhere => None,
            Gathered::Here { particles, removed, unreached, cpu } => Some(Simulation {
                params: self.params,
                reference: self.reference,
                state: State {
                    particles,
                    bodies: self.state.bodies.clone(),
                    moving: self.state.moving.clone(),
                    step: self.state.step,
                    removed,
                },
                damping: self.damping.clone(),
                body_density: self.body_density.clone(),
                tank: self.tank,
                timers: self.timers,
                extra_sorts: self.extra_sorts,
                sorts: self.sorts,
                unreached,
                backend: cpu,
            }),
        }
    }
}
