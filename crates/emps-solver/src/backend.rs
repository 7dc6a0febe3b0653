//! The seam between the time step and the machinery that runs it (`ARCHITECTURE.md`: state,
//! stages, backend).
//!
//! [`Simulation::advance`](crate::Simulation::advance) is the list of METHOD.md section 5's
//! stages; each is a call on a [`Backend`] over the [`State`]. Two backends
//! implement it:
//!
//! - [`Cpu`](crate::cpu::Cpu): one process. It owns the neighbour grid, the work arrays, the
//!   skin's drift and the SIMD operator passes.
//! - [`Split`](crate::split::Split): one rank of a case split over several
//!   ([`crate::domain`]). It wraps a `Cpu` over its slab and halo and adds the exchanges: halo
//!   refreshes (overlapped with the interior's work), migration at a rebuild, reductions in the
//!   one-process order.
//!
//! A GPU backend would implement the same stages over device arrays, with `download` for output.
//! What couplings (bodies' contacts and forces) and observers (instruments) ask of the
//! particles' neighbourhoods goes through [`Backend::grid`] for now: a GPU backend would keep a
//! host-side grid for them, or these queries would become methods here.

use std::sync::Arc;

use glam::DVec3;

use crate::domain::{Comm, Zones};
use crate::kernel::ReferenceValues;
use crate::neighbours::{CellGrid, Filter};
use crate::params::Parameters;
use crate::particles::{Kind, Particles};
use crate::rigid_body::{RigidBody, TangentialSpring};
use crate::simulation::{CommStats, GridState, SetupError};
use crate::Motion;

/// What a checkpoint holds: the particles, the bodies, the moving walls, the step count and the
/// particles taken out so far. The stages change it; observers read it.
#[derive(Clone, Debug, Default)]
pub struct State {
    pub particles: Particles,
    /// The rigid bodies; particle group g > 0 of kind Rigid belongs to body g - 1.
    pub bodies: Vec<RigidBody>,
    /// Walls with a prescribed motion (gates, wave makers); wall particle group g > 0 moves
    /// with entry g - 1.
    pub moving: Vec<Motion>,
    /// Steps done.
    pub step: u64,
    /// Particles taken out of the computation, by kind.
    pub removed: [u64; 4],
}

/// The constants the stages read besides the state.
#[derive(Clone, Copy)]
pub struct Setup<'a> {
    pub params: &'a Parameters,
    pub reference: &'a ReferenceValues,
    /// Density of each rigid body (kg/m^3), by group - 1.
    pub body_density: &'a [f64],
}

impl<'a> Setup<'a> {
    /// Mass of particle i (kg): rho l0^3 with the fluid's or its body's density.
    pub fn mass<'k>(&self, kind: &'k [Kind], group: &'k [u16]) -> impl Fn(usize) -> f64 + Sync + 'k
    where
        'a: 'k,
    {
        let cell = self.params.spacing.powi(3);
        let rho0 = self.params.density;
        let bodies = self.body_density;
        move |i| if kind[i] == Kind::Rigid { bodies[group[i] as usize - 1] * cell } else { rho0 * cell }
    }
}

/// A body's per-particle terms `(cell, id, (body, force, torque))`.
pub type BodyTerm = (u32, u32, (u16, DVec3, DVec3));

/// What rank 0 gets of [`Backend::gather`].
#[allow(clippy::large_enum_variant)] // made once per gather, never stored
pub enum Gathered {
    /// Not split: observe the simulation itself.
    Whole,
    /// Another rank holds the gathered state.
    Elsewhere,
    /// The particles in the one-process order, the counts over all ranks (particles out by kind,
    /// then the unreached walls), and a one-process backend over them.
    Here { particles: Particles, removed: [u64; 4], unreached: usize, cpu: Box<crate::cpu::Cpu> },
}

/// The machinery behind the stages of a time step (METHOD.md section 5). Each stage reads and
/// writes `st`; `fresh` says the neighbour grid was just rebuilt (a split backend's halo is then
/// up to date). Every rank of a split run calls the same methods in the same order.
pub trait Backend: Send + Sync {
    /// Rebuilds the neighbour grid (sorting the particles by cell, taking out those that left the
    /// domain) when some particle may have moved farther than the skin since the last rebuild.
    /// Returns whether it did.
    fn rebuild_if_needed(&mut self, st: &mut State, setup: Setup<'_>) -> bool;
    /// 1. Viscosity and gravity: each particle's predicted velocity u*, held until
    ///    [`predictor`](Self::predictor).
    fn viscosity(&mut self, st: &mut State, setup: Setup<'_>, fresh: bool);
    /// 2. Predictor: u = u*, r = r + u* dt.
    fn predictor(&mut self, st: &mut State, setup: Setup<'_>);
    /// 3. The collision stabiliser, positions moved by its velocity changes.
    fn collision(&mut self, st: &mut State, setup: Setup<'_>, fresh: bool);
    /// 4. Number density and pressure (walls' and bodies' extrapolated where the case says so).
    ///    Returns how many boundary particles that needed a pressure got none (over all ranks).
    fn density_pressure(&mut self, st: &mut State, setup: Setup<'_>, fresh: bool) -> usize;
    /// 5. Pressure gradient: each particle's corrected velocity, held until
    ///    [`corrector`](Self::corrector).
    fn gradient(&mut self, st: &mut State, setup: Setup<'_>);
    /// 6. Corrector: positions moved by the velocity change times dt, the new velocities in.
    fn corrector(&mut self, st: &mut State, setup: Setup<'_>);

    /// Adds to the skin's drift the largest of `local` over the ranks (how far a coupling moved
    /// particles).
    fn moved(&mut self, local: f64);
    /// Every local particle, with the halo copies of other ranks' particles marked
    /// ([`Zones::is_halo`]).
    fn zones(&self) -> Zones<'_>;
    /// Per-particle terms of the sums over bodies, from every rank, in the one-process order (by
    /// cell, then id).
    fn body_terms(&mut self, terms: Vec<BodyTerm>) -> Vec<(u16, DVec3, DVec3)>;
    /// Every body's tangential springs from every rank (in any order; each pair is unique).
    fn springs(&mut self, springs: Vec<Vec<TangentialSpring>>) -> Vec<Vec<TangentialSpring>>;
    /// The fastest particle over all ranks as (speed squared, id, kind), from this rank's
    /// (speed squared, local index); the first in the one-process order among equals.
    fn worst_particle(&mut self, st: &State, local: Option<(f64, usize)>) -> Option<(f64, u32, Kind)>;
    /// The owned particles (only those in one of `boxes`, each (lo, hi), where given; on a
    /// periodic y axis also those a box reaches across the seam) for rank 0 to observe
    /// (collective).
    fn gather(&mut self, st: &State, boxes: Option<&[(DVec3, DVec3)]>, unreached: usize) -> Gathered;

    /// The neighbour grid over the local particles, as last built (point and box queries of the
    /// instruments, the bodies' contacts).
    fn grid(&self) -> &CellGrid;
    /// Uses neighbour filter `f` where the CPU has it, else the best below it; returns the one
    /// in use.
    fn set_filter(&mut self, f: Filter) -> Filter;
    /// Bound on how far any particle has moved since the grid was last built (m).
    fn drift(&self) -> f64;
    /// The neighbour grid's state for a checkpoint.
    fn grid_state(&self) -> GridState;
    /// The free-slip walls' normals, where the walls are free-slip.
    fn slip(&self) -> Option<&crate::slip::Slip>;
    /// Bytes of the backend's work arrays (per-particle arrays beyond the state's and the grid).
    fn work_bytes(&self) -> f64;
    /// This rank and the rank count (0 and 1 on one process).
    fn rank(&self) -> (usize, usize);
    /// Exchange traffic and time of this rank.
    fn comm_stats(&self, st: &State) -> CommStats;
    /// This backend over the ranks of `comm` (the state cut down to this rank's slab and halo);
    /// itself where it is split already.
    fn split(self: Box<Self>, st: &mut State, params: &Parameters, comm: Arc<dyn Comm>) -> Result<Box<dyn Backend>, SetupError>;
}
