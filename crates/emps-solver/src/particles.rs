//! The particle set, as a structure of arrays.

use glam::DVec3;
use rayon::prelude::*;

/// What a particle is (METHOD.md sections 5 to 7).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, serde::Serialize, serde::Deserialize)]
#[repr(u8)]
pub enum Kind {
    /// Water: moves under gravity, viscosity and pressure.
    Fluid = 0,
    /// Wall: fixed or prescribed motion; gets a pressure and pushes the fluid.
    Wall = 1,
    /// Dummy: behind the walls; counts in the number density only (pressure zero).
    Dummy = 2,
    /// Rigid-body particle: moves like fluid, then its body's rigid motion is imposed.
    Rigid = 3,
}

impl Kind {
    pub const ALL: [Kind; 4] = [Kind::Fluid, Kind::Wall, Kind::Dummy, Kind::Rigid];

    pub fn name(self) -> &'static str {
        match self {
            Kind::Fluid => "fluid",
            Kind::Wall => "wall",
            Kind::Dummy => "dummy",
            Kind::Rigid => "rigid",
        }
    }

    /// Fluid and rigid particles are integrated; walls and dummies are prescribed.
    #[inline(always)]
    pub fn moves_freely(self) -> bool {
        matches!(self, Kind::Fluid | Kind::Rigid)
    }

    /// A wall or dummy particle of the fixed boundary (group 0: the tank and the obstacles, not
    /// a gate or paddle): it never moves.
    #[inline(always)]
    pub fn is_fixed_boundary(self, group: u16) -> bool {
        matches!(self, Kind::Wall | Kind::Dummy) && group == 0
    }
}

/// All particles. Arrays are reordered by cell regularly; `id` follows each particle.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Particles {
    /// Position (m).
    pub pos: Vec<DVec3>,
    /// Velocity (m/s).
    pub vel: Vec<DVec3>,
    pub kind: Vec<Kind>,
    /// Gate number + 1 for gate particles, body number + 1 for rigid ones, 0 otherwise.
    pub group: Vec<u16>,
    /// Creation index, stable across reorders.
    pub id: Vec<u32>,
    /// Pressure (Pa) from the last step.
    pub pressure: Vec<f64>,
    /// Particle number density n (dimensionless) from the last step.
    pub number_density: Vec<f64>,
    /// What density diffusion has added to each particle's summed number density so far
    /// (`Parameters::density_diffusion`, see [`crate::number_density`]; non-zero for fluid
    /// particles only). Empty when the case has none, and until the run starts; a checkpoint
    /// keeps it.
    pub density_offset: Vec<f64>,
    /// Each particle's running average of the packing correction's mean (1 / m, the sum `S`'s
    /// units; `Parameters::packing_time`, see [`crate::pressure_gradient`]; non-zero for fluid
    /// particles only). Empty when the case has none, and until the run starts; a checkpoint
    /// keeps it.
    pub packing_average: Vec<[f32; 3]>,
}

impl Particles {
    pub fn len(&self) -> usize {
        self.pos.len()
    }

    pub fn is_empty(&self) -> bool {
        self.pos.is_empty()
    }

    /// Appends a particle at rest, with the next id (its index).
    pub fn push(&mut self, pos: DVec3, kind: Kind, group: u16) {
        self.push_moving(pos, DVec3::ZERO, kind, group, self.pos.len() as u32);
    }

    /// Appends a particle with velocity `vel` and id `id` (no pressure yet).
    pub fn push_moving(&mut self, pos: DVec3, vel: DVec3, kind: Kind, group: u16, id: u32) {
        self.id.push(id);
        self.pos.push(pos);
        self.vel.push(vel);
        self.kind.push(kind);
        self.group.push(group);
        self.pressure.push(0.0);
        self.number_density.push(0.0);
        if !self.density_offset.is_empty() {
            self.density_offset.push(0.0);
        }
        if !self.packing_average.is_empty() {
            self.packing_average.push([0.0; 3]);
        }
    }

    /// Keeps the particles that `order` lists (indices into the present arrays), in that
    /// order: every field gathered alike.
    pub fn select(&mut self, order: &[u32]) {
        take_in_order(&mut self.pos, order);
        take_in_order(&mut self.vel, order);
        take_in_order(&mut self.kind, order);
        take_in_order(&mut self.group, order);
        take_in_order(&mut self.id, order);
        take_in_order(&mut self.pressure, order);
        take_in_order(&mut self.number_density, order);
        if !self.density_offset.is_empty() {
            take_in_order(&mut self.density_offset, order);
        }
        if !self.packing_average.is_empty() {
            take_in_order(&mut self.packing_average, order);
        }
    }

    /// Number of particles of each kind, indexed by `Kind as usize`.
    pub fn counts(&self) -> [usize; 4] {
        let mut c = [0; 4];
        for k in &self.kind {
            c[*k as usize] += 1;
        }
        c
    }
}

/// Keeps the entries of `v` that `order` lists (indices into `v`), in that order, in a new
/// array (the old one is freed).
pub(crate) fn take_in_order<T: Copy + Send + Sync>(v: &mut Vec<T>, order: &[u32]) {
    take_in_order_through(v, order, &mut Vec::new());
}

/// [`take_in_order`] gathering into `scratch`, which is left holding `v`'s old buffer (for a
/// caller that has an array of the same type to spare, so that no new one is allocated).
pub(crate) fn take_in_order_through<T: Copy + Send + Sync>(v: &mut Vec<T>, order: &[u32], scratch: &mut Vec<T>) {
    scratch.clear();
    scratch.par_extend(order.par_iter().map(|&o| v[o as usize]));
    std::mem::swap(v, scratch);
}
