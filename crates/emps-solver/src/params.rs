//! Parameters of the method, with their units and defaults.

use glam::DVec3;
use thiserror::Error;

/// Which pressure-gradient normalisation to use (METHOD.md sections 3 and 5a).
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum GradientForm {
    /// The study's operator: `d / n0_grad * sum (P_j + P_i) r_ij / r^2 w_grad`.
    Study,
    /// The same sum divided by `max(sum_j w_grad, n0_grad)` instead of `n0_grad`, so a particle
    /// with more neighbours than the ideal lattice (a disordered set) is not over-pushed. The
    /// default: still water then reads within 5 % of rho0 g h at every depth (see the tests),
    /// though its pressure rises at only about 0.98 rho0 g (see `Consistent`).
    Corrected,
    /// `d / n0_grad * sum (a_j P_j + a_i P_i) r_ij / r^2 w_grad` with `a = (n0 / n)^2` and `n / n0 =
    /// 1 + P / (rho0 c^2)` (the equation of state): the MPS analogue of the symmetric SPH gradient
    /// `sum m_j (P_i / rho_i^2 + P_j / rho_j^2)`. The plain symmetric sum reads a density gradient as
    /// a pressure gradient (`2 P grad n / n`, about 3 % of rho0 g at the bottom of 0.2 m of water at
    /// Mach 0.2), so the water's own pressures settle that much below hydrostatic; these weights
    /// cancel that term, and the pairs still exchange opposite forces.
    Consistent,
}

/// Where the pressures of wall, dummy and rigid-body particles come from (see [`crate::wall_pressure`]).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum WallPressure {
    /// The study's: walls and rigid particles get `P = c^2 (rho - rho0)` from their own number
    /// density like fluid; dummies get none. A body resting on a wall then feels the pressure
    /// of a lattice that is barely compressed under it, not the water's (too little buoyancy).
    #[default]
    Density,
    /// Extrapolated from the fluid within re with the hydrostatic term, and carried on through
    /// walls and bodies out of the fluid's reach (under a body's footprint). The default.
    Extrapolated,
}

/// Everything the solver needs besides the particles. Lengths in metres, times in seconds.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Parameters {
    /// Particle spacing l0 (m).
    pub spacing: f64,
    /// Effective radius re as a multiple of l0 (default 2.1).
    pub effective_radius: f64,
    /// Fluid density rho0 (kg/m^3, default 1000).
    pub density: f64,
    /// Kinematic viscosity nu (m^2/s, default 1e-6).
    pub viscosity: f64,
    /// Gravity (m/s^2, default (0, 0, -9.81)).
    pub gravity: DVec3,
    /// Sound speed c (m/s) of the equation of state `P = c^2 (rho - rho0)`.
    pub sound_speed: f64,
    /// Time step (s).
    pub dt: f64,
    /// Predicted maximum speed u_max (m/s): sets c by the Mach number and the blow-up limit.
    pub max_speed: f64,
    /// Collision distance as a multiple of l0 (default 0.5).
    pub collision_distance: f64,
    /// Restitution coefficient of the collision stabiliser (default 0.2).
    pub restitution: f64,
    pub gradient: GradientForm,
    /// How walls, dummies and rigid particles get their pressure (checkpoints written before
    /// this field existed read as the study's `Density`).
    #[serde(default)]
    pub wall_pressure: WallPressure,
    /// Particles outside this box are taken out of the computation (m).
    pub domain_min: DVec3,
    pub domain_max: DVec3,
    /// Neighbour-search margin as a multiple of l0 (default 0.1): the cell grid is rebuilt only
    /// when particles have moved farther than this since it was built.
    pub skin: f64,
    /// Cells of the neighbour grid per search reach along x, y and z (1 to 3 each; default
    /// [3, 1, 1]: rows along x, in which particles are contiguous in memory, are cut finely,
    /// so few rows of about 30 candidates each are scanned, which suits the 16-wide filter).
    pub cells_per_reach: [usize; 3],
    /// A speed above this multiple of `max_speed`, or a non-finite value, stops the run (default 10).
    pub blow_up_factor: f64,
    /// The y axis is periodic over `[domain_min.y, domain_max.y)`: what leaves one side comes
    /// back at the other, and particles near one side see those near the other as neighbours
    /// (default false).
    #[serde(default)]
    pub periodic_y: bool,
    /// Whether the wall lattice drags the fluid along a wall (the study's) or pushes only along
    /// the wall's normal (a free-slip wall; see [`crate::slip`]). Checkpoints written before
    /// this field existed read as the study's.
    #[serde(default)]
    pub wall_slip: crate::slip::WallSlip,
    /// Artificial viscosity alpha (dimensionless, default 0: the study's method, none): fluid pairs
    /// that approach each other feel a viscosity `alpha c l0` along the line between them (see
    /// [`crate::viscosity`]). Checkpoints written before this field existed read as 0.
    #[serde(default)]
    pub artificial_viscosity: f64,
    /// Density diffusion delta (dimensionless; `Parameters::new` sets 0: none, the study's summed
    /// density; the case file's default is [`DEFAULT_DENSITY_DIFFUSION`]).
    /// See [`crate::number_density`].
    #[serde(default)]
    pub density_diffusion: f64,
    /// Density diffusion's step taken in the pressure gradient's neighbour pass instead of a
    /// pass of its own (default false). The benchmark then runs 1.26 to 1.35 times as fast with
    /// the case file's defaults (docs/validation.md); the step's pressures are then those of its densities before the step's diffusion (which the
    /// offsets carry into the next step), so the pressures are somewhat noisier
    /// (docs/validation.md). See [`crate::number_density`]. Checkpoints written before this field
    /// existed read as false.
    #[serde(default)]
    pub fused_diffusion: bool,
    /// The packing correction's surface cut-off (dimensionless; `Parameters::new` sets 0, the case
    /// file's default is [`DEFAULT_PACKING_CORRECTION`]; 0: none, the symmetric
    /// gradient as it is). Above 0, each fluid particle's pressure gradient loses the
    /// neighbourhood mean of its zeroth-order term `2 P_i (d / N_i) sum r_ij / r^2 w_grad`, except
    /// near the free surface: where the particle or a fluid neighbour has `|sum r_ij / r^2 w_grad|
    /// d l0 / n0_grad` above this value (the bulk reads under 0.05, the surface 0.6 to 1). See
    /// [`crate::pressure_gradient`]. Checkpoints written before this field existed read as 0.
    #[serde(default)]
    pub packing_correction: f64,
    /// The time constant (s) of each fluid particle's running average of the packing
    /// correction's mean (`Parameters::new` sets 0, the case file's default is
    /// [`DEFAULT_PACKING_TIME`]; 0: the mean of the step itself). Above 0, the correction takes
    /// out the mean's running average `A += (S_mean - A) dt / packing_time` (reset to 0 while the
    /// particle or a fluid neighbour is at the free surface) in place of the step's mean, so
    /// that it removes the weight that a packing carries but leaves the particle-scale jostle
    /// its restoring force (docs/armour.md). Checkpoints written before this field existed read
    /// as 0.
    #[serde(default)]
    pub packing_time: f64,
}

/// The case file's default density diffusion delta (`Parameters::new` keeps 0, the study's
/// summed density). With [`DEFAULT_PACKING_CORRECTION`] it gives bodies resting on the floor, or
/// at rest in water that a surge has laid down, their buoyancy within 1 % (docs/validation.md).
pub const DEFAULT_DENSITY_DIFFUSION: f64 = 0.1;
/// The case file's default packing-correction cut-off (`Parameters::new` keeps 0, none).
pub const DEFAULT_PACKING_CORRECTION: f64 = 0.08;
/// The case file's default time constant of the packing correction's running average (s).
/// Measured at l0 = 10 mm (docs/armour.md, docs/validation.md): with 3 s a still armour layer's
/// blocks stay below 1 mm/s at 98 % of the outputs and a resting tetrapod feels its buoyancy
/// within 0.5 % from 3 s on (0.9 s does not calm the blocks); the price is the lag, about this
/// long, wherever a packing is new (a run's start, after a surge).
pub const DEFAULT_PACKING_TIME: f64 = 3.0;

/// The study's Mach number for the sound speed.
pub const MACH: f64 = 0.2;
/// Recommended acoustic Courant number c dt / l0.
pub const ACOUSTIC_COURANT: f64 = 0.4;
/// Recommended velocity Courant number u_max dt / l0.
pub const VELOCITY_COURANT: f64 = 0.2;

impl Parameters {
    /// Defaults for a spacing, a maximum speed and a domain: c = u_max / 0.2 and dt from the
    /// Courant limits.
    pub fn new(spacing: f64, max_speed: f64, domain_min: DVec3, domain_max: DVec3) -> Parameters {
        let sound_speed = max_speed / MACH;
        let mut p = Parameters {
            spacing,
            effective_radius: 2.1,
            density: 1000.0,
            viscosity: 1e-6,
            gravity: DVec3::new(0.0, 0.0, -9.81),
            sound_speed,
            dt: 0.0,
            max_speed,
            collision_distance: 0.5,
            restitution: 0.2,
            gradient: GradientForm::Corrected,
            wall_pressure: WallPressure::Extrapolated,
            domain_min,
            domain_max,
            skin: 0.1,
            cells_per_reach: [3, 1, 1],
            blow_up_factor: 10.0,
            periodic_y: false,
            wall_slip: crate::slip::WallSlip::Study,
            artificial_viscosity: 0.0,
            density_diffusion: 0.0,
            fused_diffusion: false,
            packing_correction: 0.0,
            packing_time: 0.0,
        };
        p.dt = p.auto_dt();
        p
    }

    /// The periodic y axis's length in spacings (None when y is not periodic).
    pub fn period_cells(&self) -> Option<i64> {
        self.periodic_y.then(|| ((self.domain_max.y - self.domain_min.y) / self.spacing).round() as i64)
    }

    /// re (m).
    pub fn re(&self) -> f64 {
        self.effective_radius * self.spacing
    }

    /// The neighbour search's reach (m): re plus twice the skin (see [`crate::neighbours`]).
    pub fn search_reach(&self) -> f64 {
        self.re() + 2.0 * self.skin * self.spacing
    }

    /// The largest dt within both Courant limits.
    pub fn auto_dt(&self) -> f64 {
        (ACOUSTIC_COURANT * self.spacing / self.sound_speed).min(VELOCITY_COURANT * self.spacing / self.max_speed)
    }

    /// Density diffusion's explicit step number `dt delta re c 2d / lambda0` (with lambda0 of
    /// the cubic lattice): the share of its difference from its neighbours' that a particle's
    /// density gives up in a step. Above 1 the diffusion is unstable.
    pub fn diffusion_number(&self) -> f64 {
        let lambda0 = crate::kernel::ReferenceValues::cubic_lattice(self.spacing, self.re()).lambda0;
        self.dt * self.density_diffusion * self.re() * self.sound_speed * 6.0 / lambda0
    }

    /// c dt / l0.
    pub fn acoustic_courant(&self) -> f64 {
        self.sound_speed * self.dt / self.spacing
    }

    /// u_max dt / l0.
    pub fn velocity_courant(&self) -> f64 {
        self.max_speed * self.dt / self.spacing
    }

    /// Warnings worth printing before a run (a dt beyond the recommended Courant limits).
    pub fn warnings(&self) -> Vec<String> {
        let mut w = Vec::new();
        if self.acoustic_courant() > ACOUSTIC_COURANT * 1.0001 {
            w.push(format!(
                "dt = {:.3e} s gives an acoustic Courant number c dt / l0 = {:.3} (c = {:.3} m/s, l0 = {} m), above the recommended {ACOUSTIC_COURANT}; \
                 the method blows up between 1.0 and 1.2",
                self.dt,
                self.acoustic_courant(),
                self.sound_speed,
                self.spacing
            ));
        }
        if self.velocity_courant() > VELOCITY_COURANT * 1.0001 {
            w.push(format!(
                "dt = {:.3e} s gives a velocity Courant number u_max dt / l0 = {:.3} (u_max = {:.3} m/s), above the recommended {VELOCITY_COURANT}",
                self.dt,
                self.velocity_courant(),
                self.max_speed
            ));
        }
        w
    }

    /// Checks that every value is usable, naming the first that is not.
    pub fn validate(&self) -> Result<(), ParameterError> {
        let positive = [
            ("spacing", self.spacing),
            ("effective_radius", self.effective_radius),
            ("density", self.density),
            ("sound_speed", self.sound_speed),
            ("dt", self.dt),
            ("max_speed", self.max_speed),
            ("collision_distance", self.collision_distance),
            ("skin", self.skin),
            ("blow_up_factor", self.blow_up_factor),
        ];
        for (name, v) in positive {
            if !(v.is_finite() && v > 0.0) {
                return Err(ParameterError::NotPositive { name, value: v });
            }
        }
        if !(self.viscosity.is_finite() && self.viscosity >= 0.0) {
            return Err(ParameterError::NotPositive { name: "viscosity", value: self.viscosity });
        }
        if !(0.0..=1.0).contains(&self.artificial_viscosity) {
            return Err(ParameterError::OutOfRange { name: "artificial_viscosity", value: self.artificial_viscosity, range: "0 to 1" });
        }
        if !(0.0..=1.0).contains(&self.density_diffusion) {
            return Err(ParameterError::OutOfRange { name: "density_diffusion", value: self.density_diffusion, range: "0 to 1" });
        }
        if !(0.0..=1.0).contains(&self.packing_correction) {
            return Err(ParameterError::OutOfRange { name: "packing_correction", value: self.packing_correction, range: "0 to 1" });
        }
        if !(self.packing_time.is_finite() && self.packing_time >= 0.0) {
            return Err(ParameterError::OutOfRange {
                name: "packing_time",
                value: self.packing_time,
                range: "0 to infinity seconds (0: the step's own mean)",
            });
        }
        if self.density_diffusion > 0.0 && self.diffusion_number() > 1.0 {
            return Err(ParameterError::DiffusionUnstable { value: self.diffusion_number(), delta: self.density_diffusion });
        }
        if !(0.0..=1.0).contains(&self.restitution) {
            return Err(ParameterError::OutOfRange { name: "restitution", value: self.restitution, range: "0 to 1" });
        }
        if self.effective_radius < 1.5 || self.effective_radius > 4.0 {
            return Err(ParameterError::OutOfRange {
                name: "effective_radius",
                value: self.effective_radius,
                range: "1.5 to 4 (times l0)",
            });
        }
        if let Some(&m) = self.cells_per_reach.iter().find(|m| !(1..=3).contains(*m)) {
            return Err(ParameterError::OutOfRange { name: "cells_per_reach", value: m as f64, range: "1 to 3" });
        }
        if !self.gravity.is_finite() {
            return Err(ParameterError::NotFinite { name: "gravity" });
        }
        if !(self.domain_min.is_finite() && self.domain_max.is_finite() && self.domain_min.cmplt(self.domain_max).all()) {
            return Err(ParameterError::NotFinite { name: "domain" });
        }
        Ok(())
    }
}

#[non_exhaustive]
#[derive(Debug, Error, PartialEq)]
pub enum ParameterError {
    #[error("{name} must be a positive finite number, got {value}")]
    NotPositive { name: &'static str, value: f64 },
    #[error("{name} must be within {range}, got {value}")]
    OutOfRange { name: &'static str, value: f64, range: &'static str },
    #[error("{name} must be finite (and the domain's min below its max)")]
    NotFinite { name: &'static str },
    #[error("density_diffusion = {delta} is unstable at this dt: the diffusion number dt delta re c 2d / lambda0 is {value:.3}, above 1; lower density_diffusion or dt")]
    DiffusionUnstable { value: f64, delta: f64 },
}

impl ParameterError {
    /// The parameter it names.
    pub fn name(&self) -> &'static str {
        match self {
            ParameterError::NotPositive { name, .. } | ParameterError::OutOfRange { name, .. } | ParameterError::NotFinite { name } => name,
            ParameterError::DiffusionUnstable { .. } => "density_diffusion",
        }
    }
}
