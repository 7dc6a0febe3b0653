//! The case file (TOML): reading, validation with the field's path and line, and building the
//! scene. The fields are documented in docs/case-file.md.

use std::path::{Path, PathBuf};

use emps_geometry::DVec3;
use emps_solver::initial::{hydrostatic, InitialState};
use emps_solver::{
    build_scene, BodySpec, Box3, Damping, Gate, GateSpec, GradientForm, Motion, Parameters, Particles, RigidBody, SceneReport, SceneSpec,
    SolidSpec, TankSpec, WallPressure,
};
use serde::Deserialize;

fn default_re() -> f64 {
    2.1
}
fn default_density() -> f64 {
    1000.0
}
fn default_viscosity() -> f64 {
    1e-6
}
fn default_gravity() -> [f64; 3] {
    [0.0, 0.0, -9.81]
}
fn default_mach() -> f64 {
    0.2
}
fn default_collision() -> f64 {
    0.5
}
fn default_restitution() -> f64 {
    0.2
}
fn default_layers() -> usize {
    2
}
fn default_one() -> f64 {
    1.0
}
fn default_gradient() -> GradientForm {
    GradientForm::Corrected
}
fn default_true() -> bool {
    true
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CaseFile {
    pub simulation: SimulationSection,
    #[serde(default)]
    pub output: OutputSection,
    pub tank: TankSection,
    #[serde(default)]
    pub fluid: Vec<BoxSection>,
    #[serde(default)]
    pub gate: Vec<GateSection>,
    #[serde(default)]
    pub paddle: Vec<crate::wavemaker::PaddleSection>,
    #[serde(default)]
    pub damping: Vec<crate::wavemaker::DampingSection>,
    #[serde(default)]
    pub obstacle: Vec<ObstacleSection>,
    #[serde(default)]
    pub slope: Vec<SlopeSection>,
    #[serde(default)]
    pub body: Vec<BodySection>,
    #[serde(default)]
    pub armour: Vec<ArmourSection>,
    /// When the armour's settling phase in air ends.
    #[serde(default)]
    pub settle: SettleSection,
    #[serde(default)]
    pub gauge: Vec<GaugeSection>,
    #[serde(default)]
    pub pressure_sensor: Vec<SensorSection>,
    #[serde(default)]
    pub probe: Vec<ProbeSection>,
    #[serde(default)]
    pub load: Vec<LoadSection>,
    #[serde(default)]
    pub front: Vec<FrontSection>,
}

/// `[[front]]`: how far the water has run along a line on the floor.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FrontSection {
    pub name: Option<String>,
    /// (x, y) where the line starts, in the water at t = 0 (m).
    pub start: [f64; 2],
    /// "+x", "-x", "+y" or "-y" (default "+x").
    pub direction: Option<String>,
    /// Radius of the line's gauges (m; default 1.5 l0).
    pub radius: Option<f64>,
    /// Depth from which a gauge counts as wet (m; default l0 / 2).
    pub threshold: Option<f64>,
    pub interval: Option<f64>,
}

/// `[[gauge]]`: water level at (x, y).
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GaugeSection {
    pub name: Option<String>,
    /// (x, y) of the gauge (m).
    pub position: [f64; 2],
    /// Horizontal radius of the column (m; default 1.5 l0).
    pub radius: Option<f64>,
    /// Seconds between samples (default: every step).
    pub interval: Option<f64>,
}

/// `[[pressure_sensor]]`: pressure at a point of a surface.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SensorSection {
    pub name: Option<String>,
    /// The point on the surface at t = 0 (m).
    pub position: [f64; 3],
    /// Face diameter (m; default l0).
    pub diameter: Option<f64>,
    pub interval: Option<f64>,
    /// Seconds over which a trailing mean of the pressure is also written (sampled every step;
    /// default none).
    pub average: Option<f64>,
    /// "load" (on a tank face, the default there: the fluid's load on the face around the sensor
    /// per area) or "fluid" (the fluid's pressure near the sensor; the only one elsewhere).
    pub estimator: Option<String>,
    /// Carried by this body (its name) ...
    pub body: Option<String>,
    /// ... or by this gate (index from 0) ...
    pub gate: Option<usize>,
    /// ... or by this paddle (index from 0).
    pub paddle: Option<usize>,
}

/// `[[probe]]`: pressure and velocity at a point in the water.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ProbeSection {
    pub name: Option<String>,
    pub position: [f64; 3],
    /// Reach of the average (m; default re).
    pub radius: Option<f64>,
    pub interval: Option<f64>,
}

/// `[[load]]`: force and moment of the fluid on one part.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LoadSection {
    pub name: Option<String>,
    /// A tank face: "floor", "x_min", "x_max", "y_min", "y_max" ...
    pub face: Option<String>,
    /// ... or a gate (index from 0), a paddle (index from 0), an obstacle (index from 0), or a
    /// body (its name).
    pub gate: Option<usize>,
    pub paddle: Option<usize>,
    pub obstacle: Option<usize>,
    pub body: Option<String>,
    /// Point the moment is taken about (m; default: the part's centre at t = 0; bodies: their
    /// centre of mass, always).
    pub about: Option<[f64; 3]>,
    pub interval: Option<f64>,
}

fn default_friction() -> f64 {
    0.6
}

/// Where a body's mass and inertia come from.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum MassFrom {
    /// The CAD solid: mesh volume times density, mesh inertia (the same at every spacing).
    Cad,
    /// The voxelised particles (the study's way).
    Particles,
}

fn default_mass_from() -> MassFrom {
    MassFrom::Cad
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BodySection {
    pub name: Option<String>,
    /// STL file, relative to the case file's folder, or...
    pub file: Option<String>,
    /// ...a built-in shape: "tetrapod".
    pub shape: Option<String>,
    #[serde(default)]
    pub unit: Option<String>,
    #[serde(default = "default_one")]
    pub scale: f64,
    #[serde(default)]
    pub rotate: [f64; 3],
    #[serde(default)]
    pub translate: [f64; 3],
    /// Lower the body until its lowest point touches the tank floor.
    #[serde(default)]
    pub on_floor: bool,
    pub density: f64,
    #[serde(default = "default_mass_from")]
    pub mass_from: MassFrom,
    #[serde(default = "default_friction")]
    pub friction: f64,
    #[serde(default)]
    pub velocity: [f64; 3],
    #[serde(default)]
    pub angular_velocity: [f64; 3],
}

/// `[[armour]]`: `count` copies of one block with random orientations, dropped in air from the
/// region `min` to `max` until they rest, before the water and the waves start.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ArmourSection {
    /// Names the blocks `name_001`, `name_002`, ... (default the shape or the file's stem).
    pub name: Option<String>,
    pub file: Option<String>,
    pub shape: Option<String>,
    #[serde(default)]
    pub unit: Option<String>,
    #[serde(default = "default_one")]
    pub scale: f64,
    pub density: f64,
    #[serde(default = "default_mass_from")]
    pub mass_from: MassFrom,
    #[serde(default = "default_friction")]
    pub friction: f64,
    pub count: usize,
    /// The drop region (m): the blocks are placed on a grid in it, lowest row first.
    pub min: [f64; 3],
    pub max: [f64; 3],
    /// Seed of the orientations (the same seed, the same layer).
    #[serde(default = "default_seed")]
    pub seed: u64,
}

/// A solid's density and friction, as `[[body]]` and `[[armour]]` give them: the field and the
/// message where one is wrong.
fn check_material(density: f64, friction: f64) -> Result<(), (&'static str, String)> {
    if !(density.is_finite() && density > 0.0) {
        return Err(("density", format!("density must be a positive number in kg/m^3, got {density}")));
    }
    if !(friction.is_finite() && friction >= 0.0) {
        return Err(("friction", format!("friction must be zero or more, got {friction}")));
    }
    Ok(())
}

fn default_seed() -> u64 {
    1
}

/// `[settle]`: the settling phase ends when every block's fastest point is slower than `speed`
/// for `quiet_time`, or after `max_time`.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SettleSection {
    #[serde(default = "default_settle_speed")]
    pub speed: f64,
    #[serde(default = "default_settle_quiet")]
    pub quiet_time: f64,
    #[serde(default = "default_settle_max")]
    pub max_time: f64,
}

impl Default for SettleSection {
    fn default() -> SettleSection {
        SettleSection { speed: default_settle_speed(), quiet_time: default_settle_quiet(), max_time: default_settle_max() }
    }
}

fn default_settle_speed() -> f64 {
    emps_solver::armour::SettleOptions::default().speed
}
fn default_settle_quiet() -> f64 {
    emps_solver::armour::SettleOptions::default().quiet_time
}
fn default_settle_max() -> f64 {
    emps_solver::armour::SettleOptions::default().max_time
}

/// One armour layer as laid: its blocks are bodies `first .. first + count` of the run.
#[derive(Debug, Clone, serde::Serialize)]
pub struct ArmourInfo {
    pub name: String,
    pub first: usize,
    pub count: usize,
    /// The block's nominal size D_n = V^(1/3) (m): a block moved by more than D_n / 2 counts as
    /// displaced.
    pub nominal_size: f64,
    /// Width of the layer across the flume (the drop region's y extent, m), for N_od.
    pub width: f64,
    pub particles_per_block: usize,
    pub seed: u64,
}

/// What the case's bodies were made of, for the summary.
#[derive(Debug, Clone, serde::Serialize)]
pub struct BodyInfo {
    pub name: String,
    pub cad_volume: f64,
    pub particles: usize,
    pub particle_volume: f64,
    pub mass: f64,
    pub mass_from: String,
    /// The CAD surface at t = 0 (world coordinates), drawn at each snapshot's pose.
    #[serde(skip)]
    pub mesh: emps_geometry::Mesh,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SimulationSection {
    pub spacing: f64,
    pub end_time: f64,
    pub dt: Option<f64>,
    #[serde(default = "default_re")]
    pub effective_radius: f64,
    #[serde(default = "default_density")]
    pub density: f64,
    #[serde(default = "default_viscosity")]
    pub viscosity: f64,
    #[serde(default = "default_gravity")]
    pub gravity: [f64; 3],
    pub max_speed: Option<f64>,
    pub sound_speed: Option<f64>,
    #[serde(default = "default_mach")]
    pub mach: f64,
    #[serde(default = "default_collision")]
    pub collision_distance: f64,
    #[serde(default = "default_restitution")]
    pub restitution: f64,
    #[serde(default = "default_gradient")]
    pub gradient: GradientForm,
    #[serde(default = "default_wall_pressure")]
    pub wall_pressure: WallPressure,
    #[serde(default = "default_initial_state")]
    pub initial_state: InitialState,
    #[serde(default)]
    pub wall_slip: emps_solver::WallSlip,
    #[serde(default)]
    pub artificial_viscosity: f64,
    /// None: [`emps_solver::params::DEFAULT_DENSITY_DIFFUSION`] (kept apart so that a refusal can
    /// say the value is the default).
    pub density_diffusion: Option<f64>,
    #[serde(default = "default_packing_correction")]
    pub packing_correction: f64,
    /// The packing correction's running average's time constant (s; `Parameters::packing_time`).
    #[serde(default = "default_packing_time")]
    pub packing_time: f64,
    /// Density diffusion's step in the pressure gradient's pass (`Parameters::fused_diffusion`).
    #[serde(default)]
    pub fused_diffusion: bool,
}

fn default_packing_correction() -> f64 {
    emps_solver::params::DEFAULT_PACKING_CORRECTION
}

fn default_packing_time() -> f64 {
    emps_solver::params::DEFAULT_PACKING_TIME
}

fn default_initial_state() -> InitialState {
    InitialState::Lattice
}

fn default_wall_pressure() -> WallPressure {
    WallPressure::Extrapolated
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct OutputSection {
    /// Seconds between snapshots and log lines (default: end_time / 50).
    pub interval: Option<f64>,
    /// Seconds between checkpoints (default: 1 s; 0 for none).
    pub checkpoint_interval: Option<f64>,
    /// Write VTU snapshots (default true).
    #[serde(default = "default_true")]
    pub snapshots: bool,
    /// Write the wall, dummy and obstacle particles (with their pressure) in every snapshot,
    /// not only once in `boundary.vtu` (default false).
    #[serde(default)]
    pub wall_pressure: bool,
    /// Floating-point values of the snapshots: "float32" (default) or "float64".
    #[serde(default = "default_precision")]
    pub precision: Precision,
    /// zlib-compress the snapshots (default true).
    #[serde(default = "default_true")]
    pub compress: bool,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Precision {
    Float32,
    Float64,
}

fn default_precision() -> Precision {
    Precision::Float32
}

impl Default for OutputSection {
    fn default() -> Self {
        OutputSection {
            interval: None,
            checkpoint_interval: None,
            snapshots: true,
            wall_pressure: false,
            precision: Precision::Float32,
            compress: true,
        }
    }
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TankSection {
    pub min: [f64; 3],
    pub max: [f64; 3],
    #[serde(default = "default_layers")]
    pub wall_layers: usize,
    #[serde(default = "default_layers")]
    pub dummy_layers: usize,
    /// Axes along which the tank repeats (no walls across them): `["y"]` or none.
    #[serde(default)]
    pub periodic: Vec<String>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BoxSection {
    pub min: [f64; 3],
    pub max: [f64; 3],
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GateSection {
    pub min: [f64; 3],
    pub max: [f64; 3],
    pub start_time: f64,
    pub velocity: [f64; 3],
    pub travel: f64,
}

/// `[[slope]]`: a plane beach or breakwater slope of wall and dummy layers across the tank.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SlopeSection {
    /// Where the slope leaves the floor, along its direction (m).
    pub toe: f64,
    /// Rise over run (1:1.5 is 0.6667).
    pub gradient: f64,
    /// The way it rises: "+x" (default) or "-x".
    pub direction: Option<String>,
    /// Its crest: it rises no higher than this above the floor (m; default the tank's top).
    pub crest: Option<f64>,
    #[serde(default = "default_layers")]
    pub wall_layers: usize,
    #[serde(default = "default_layers")]
    pub dummy_layers: usize,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ObstacleSection {
    /// STL file, relative to the case file's folder.
    pub file: String,
    #[serde(default)]
    pub unit: Option<String>,
    #[serde(default = "default_one")]
    pub scale: f64,
    #[serde(default)]
    pub rotate: [f64; 3],
    #[serde(default)]
    pub translate: [f64; 3],
    #[serde(default = "default_layers")]
    pub wall_layers: usize,
    #[serde(default = "default_layers")]
    pub dummy_layers: usize,
}

/// An error in a case file, with where it is.
#[derive(Debug)]
pub struct CaseError {
    pub file: String,
    pub line: Option<usize>,
    pub path: String,
    pub message: String,
}

impl std::fmt::Display for CaseError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self.line {
            Some(l) => write!(f, "{}:{}: {}: {}", self.file, l, self.path, self.message),
            None => write!(f, "{}: {}: {}", self.file, self.path, self.message),
        }
    }
}

impl std::error::Error for CaseError {}

/// The line of `key` in the `index`-th `[section]` or `[[section]]` block (1-based), found by
/// scanning the text; the section's header line when the key is not written out.
pub fn locate(text: &str, section: &str, index: usize, key: Option<&str>) -> Option<usize> {
    let mut seen = 0usize;
    let mut inside = false;
    let mut header_line = None;
    for (n, raw) in text.lines().enumerate() {
        let line = raw.trim();
        if line.starts_with('[') {
            let name = line.trim_start_matches('[').split(']').next().unwrap_or("").trim();
            if inside {
                break;
            }
            if name == section {
                if seen == index {
                    inside = true;
                    header_line = Some(n + 1);
                }
                seen += 1;
            }
            continue;
        }
        if inside {
            if let Some(k) = key {
                let lhs = line.split('=').next().unwrap_or("").trim();
                if line.contains('=') && lhs == k {
                    return Some(n + 1);
                }
            }
        }
    }
    header_line
}

/// A validated case, ready to build.
pub struct Case {
    pub file: PathBuf,
    /// The case file's text (for the lines of errors found after building).
    pub text: String,
    pub body_info: Vec<BodyInfo>,
    pub parsed: CaseFile,
    pub params: Parameters,
    pub spec: SceneSpec,
    pub end_time: f64,
    pub output_interval: f64,
    pub checkpoint_interval: f64,
    /// The damping zones (wave absorption).
    pub damping: Vec<Damping>,
    /// What each paddle makes (for the summary and `emps check`).
    pub paddle_info: Vec<serde_json::Value>,
    /// The armour layers' blocks at their drop poses (bodies after the `[[body]]` ones), and
    /// the layers.
    pub armour: Vec<RigidBody>,
    pub armour_info: Vec<ArmourInfo>,
    pub settle: emps_solver::armour::SettleOptions,
}

/// The section path and line an error at `offset` of `text` is in (for TOML parse errors).
fn path_at(text: &str, offset: usize) -> (usize, String) {
    let line = text[..offset.min(text.len())].matches('\n').count() + 1;
    let mut section = String::from("(top level)");
    let mut counts: std::collections::HashMap<String, usize> = Default::default();
    for raw in text.lines().take(line) {
        let l = raw.trim();
        if l.starts_with("[[") {
            let name = l.trim_matches(|c| c == '[' || c == ']').trim().to_string();
            let c = counts.entry(name.clone()).or_insert(0);
            section = format!("{name}[{}]", *c);
            *c += 1;
        } else if l.starts_with('[') {
            section = l.trim_matches(|c| c == '[' || c == ']').trim().to_string();
        }
    }
    let key = text.lines().nth(line - 1).and_then(|l| l.split_once('=')).map(|(k, _)| k.trim().to_string());
    match key {
        Some(k) if !k.starts_with('[') => (line, format!("{section}.{k}")),
        _ => (line, section),
    }
}

impl Case {
    /// Reads and validates a case file.
    pub fn load(file: &Path, end_time_override: Option<f64>) -> Result<Case, CaseError> {
        let name = file.display().to_string();
        let err =
            |line: Option<usize>, path: &str, message: String| CaseError { file: name.clone(), line, path: path.to_string(), message };
        let text = std::fs::read_to_string(file).map_err(|e| err(None, "(file)", format!("cannot read: {e}")))?;
        let parsed: CaseFile = toml::from_str(&text).map_err(|e| {
            let (line, path) = e.span().map(|s| path_at(&text, s.start)).unwrap_or((0, "(file)".into()));
            err((line > 0).then_some(line), &path, e.message().trim().to_string())
        })?;
        let at = |section: &str, index: usize, key: &str| locate(&text, section, index, Some(key));
        let s = &parsed.simulation;
        let positive = |v: f64, section: &str, key: &str| -> Result<(), CaseError> {
            if v.is_finite() && v > 0.0 {
                Ok(())
            } else {
                Err(err(at(section, 0, key), &format!("{section}.{key}"), format!("must be a positive number, got {v}")))
            }
        };
        positive(s.spacing, "simulation", "spacing")?;
        positive(s.end_time, "simulation", "end_time")?;
        if let Some(dt) = s.dt {
            positive(dt, "simulation", "dt")?;
        }
        if let Some(v) = s.max_speed {
            positive(v, "simulation", "max_speed")?;
        }
        if let Some(v) = s.sound_speed {
            positive(v, "simulation", "sound_speed")?;
        }
        positive(s.density, "simulation", "density")?;
        positive(s.mach, "simulation", "mach")?;
        positive(s.effective_radius, "simulation", "effective_radius")?;
        let end_time = end_time_override.unwrap_or(s.end_time);
        if !(end_time.is_finite() && end_time > 0.0) {
            return Err(err(None, "--end-time", format!("must be a positive number, got {end_time}")));
        }
        let l0 = s.spacing;

        // Tank.
        let t = &parsed.tank;
        let (tmin, tmax) = (DVec3::from_array(t.min), DVec3::from_array(t.max));
        if !(tmin.is_finite() && tmax.is_finite()) || (tmax - tmin).min_element() < 2.0 * l0 {
            return Err(err(
                at("tank", 0, "max"),
                "tank.max",
                format!("the tank {:?} to {:?} must be at least two spacings in every direction", t.min, t.max),
            ));
        }
        let cells = (tmax - tmin) / l0;
        if (cells - cells.round()).abs().max_element() > 1e-6 * cells.max_element() {
            return Err(err(
                at("tank", 0, "max"),
                "tank.max",
                format!("the tank's size {:?} m must be a whole number of spacings ({l0} m) along each axis", (tmax - tmin).to_array()),
            ));
        }
        if t.wall_layers == 0 || t.wall_layers + t.dummy_layers < 3 {
            return Err(err(
                at("tank", 0, "wall_layers"),
                "tank.wall_layers",
                "need at least 1 wall layer and 3 layers in all (wall + dummy) at re = 2.1 l0".into(),
            ));
        }
        let interior = Box3 { min: tmin, max: tmax };
        let mut periodic_y = false;
        for axis in &t.periodic {
            match axis.as_str() {
                "y" => periodic_y = true,
                other => {
                    return Err(err(
                        at("tank", 0, "periodic"),
                        "tank.periodic",
                        format!("'{other}' cannot be periodic: only \"y\" (across the tank's width) is supported"),
                    ))
                }
            }
        }

        // Fluid blocks.
        if parsed.fluid.is_empty() && parsed.body.is_empty() && parsed.armour.is_empty() {
            return Err(err(None, "fluid", "the case has no [[fluid]] block".into()));
        }
        let mut fluids = Vec::new();
        for (i, f) in parsed.fluid.iter().enumerate() {
            let b = Box3 { min: DVec3::from_array(f.min), max: DVec3::from_array(f.max) };
            if !(b.min.is_finite() && b.max.is_finite()) || b.min.cmpge(b.max).any() {
                return Err(err(
                    at("fluid", i, "max"),
                    &format!("fluid[{i}].max"),
                    format!("{:?} must be above min {:?} on every axis", f.max, f.min),
                ));
            }
            if !interior.contains_box(&b, 1e-9) {
                let key = if interior.contains(b.min) { "max" } else { "min" };
                return Err(err(
                    at("fluid", i, key),
                    &format!("fluid[{i}].{key}"),
                    format!("the block {:?} to {:?} is not inside the tank {:?} to {:?}", f.min, f.max, t.min, t.max),
                ));
            }
            fluids.push(b);
        }

        // Gates.
        let mut gates = Vec::new();
        let mut top = tmax.z;
        for (i, g) in parsed.gate.iter().enumerate() {
            let b = Box3 { min: DVec3::from_array(g.min), max: DVec3::from_array(g.max) };
            if !interior.contains_box(&b, 1e-9) || b.min.cmpge(b.max).any() {
                return Err(err(
                    at("gate", i, "max"),
                    &format!("gate[{i}]"),
                    format!("the plate {:?} to {:?} must be a box inside the tank", g.min, g.max),
                ));
            }
            let v = DVec3::from_array(g.velocity);
            if !v.is_finite() || !g.travel.is_finite() || g.travel < 0.0 || !g.start_time.is_finite() {
                return Err(err(
                    at("gate", i, "velocity"),
                    &format!("gate[{i}]"),
                    "velocity, travel and start_time must be finite, travel zero or more".into(),
                ));
            }
            if g.travel > 0.0 && v.length() == 0.0 {
                return Err(err(at("gate", i, "velocity"), &format!("gate[{i}].velocity"), "is zero but travel is not".into()));
            }
            top = top.max(b.max.z + g.travel * v.z.abs() / v.length().max(1e-30));
            gates.push(GateSpec { region: b, motion: Motion::Gate(Gate { velocity: v, start_time: g.start_time, travel: g.travel }) });
        }

        // Wave makers, after the gates (moving wall g + 1 of the particles' groups), and damping
        // zones.
        let water_level = fluids.iter().map(|b| b.max.z).fold(tmin.z + l0, f64::max);
        let dir = file.parent().unwrap_or(Path::new("."));
        let mut paddle_info = Vec::new();
        for (i, p) in parsed.paddle.iter().enumerate() {
            let built = crate::wavemaker::paddle(p, dir, &interior, water_level, l0, DVec3::from_array(s.gravity))
                .map_err(|(key, m)| err(at("paddle", i, key), &format!("paddle[{i}].{key}"), m))?;
            gates.push(GateSpec { region: built.region, motion: built.motion });
            paddle_info.push(built.info);
        }
        let mut damping = Vec::new();
        for (i, d) in parsed.damping.iter().enumerate() {
            damping.push(crate::wavemaker::damping(d).map_err(|(key, m)| err(at("damping", i, key), &format!("damping[{i}].{key}"), m))?);
        }

        // Obstacles: voxelised on the scene lattice (cells from the tank's inner corner).
        let mut solids = Vec::new();
        for (i, o) in parsed.obstacle.iter().enumerate() {
            let path = dir.join(&o.file);
            let cells = crate::voxelize::voxelize_for_scene(&path, o.unit.as_deref(), o.scale, o.rotate, o.translate, l0, tmin)
                .map_err(|e| err(at("obstacle", i, "file"), &format!("obstacle[{i}].file"), format!("{e:#}")))?;
            // Inside the walls and above the floor; it may rise above the walls' top (a building
            // taller than the tank): that part stands in the air.
            let mut highest = f64::NEG_INFINITY;
            let outside = cells.iter().any(|c| {
                let p = tmin + l0 * (DVec3::new(c[0] as f64, c[1] as f64, c[2] as f64) + DVec3::splat(0.5));
                highest = highest.max(p.z);
                !interior.contains(DVec3::new(p.x, p.y, p.z.min(interior.max.z - 0.25 * l0)))
            });
            if outside {
                return Err(err(
                    at("obstacle", i, "file"),
                    &format!("obstacle[{i}]"),
                    "part of the obstacle lies outside the tank's walls or below its floor".into(),
                ));
            }
            top = top.max(highest + 0.5 * l0);
            solids.push(SolidSpec { name: o.file.clone(), cells, wall_layers: o.wall_layers, dummy_layers: o.dummy_layers });
        }

        // Slopes: the lattice cells under a plane rising from the toe (after the obstacles, so
        // loads count them as obstacles from parsed.obstacle.len() on).
        for (i, sl) in parsed.slope.iter().enumerate() {
            let serr = |key: &str, m: String| err(at("slope", i, key), &format!("slope[{i}].{key}"), m);
            if !(sl.gradient.is_finite() && sl.gradient > 0.0) {
                return Err(serr("gradient", format!("must be a positive rise over run, got {}", sl.gradient)));
            }
            let sign = match sl.direction.as_deref().unwrap_or("+x") {
                "+x" => 1.0,
                "-x" => -1.0,
                other => return Err(serr("direction", format!("'{other}' is not \"+x\" or \"-x\""))),
            };
            if !(sl.toe.is_finite() && sl.toe >= tmin.x && sl.toe <= tmax.x) {
                return Err(serr("toe", format!("{} m is not within the tank's length {} to {} m", sl.toe, tmin.x, tmax.x)));
            }
            let crest = sl.crest.unwrap_or(tmax.z - tmin.z);
            if !(crest.is_finite() && crest > 0.0) {
                return Err(serr("crest", format!("must be a positive height above the floor, got {crest}")));
            }
            let n = ((tmax - tmin) / l0).round().as_i64vec3();
            let mut cells = Vec::new();
            for k in 0..n.z {
                for j in 0..n.y {
                    for ii in 0..n.x {
                        let p = tmin + l0 * (DVec3::new(ii as f64, j as f64, k as f64) + DVec3::splat(0.5));
                        let height = ((p.x - sl.toe) * sign * sl.gradient).min(crest);
                        if p.z - tmin.z < height {
                            cells.push([ii, j, k]);
                        }
                    }
                }
            }
            if cells.is_empty() {
                return Err(serr("toe", "the slope holds no lattice cell in the tank".into()));
            }
            solids.push(SolidSpec { name: format!("slope {i}"), cells, wall_layers: sl.wall_layers, dummy_layers: sl.dummy_layers });
        }

        // Rigid bodies: voxelised on the scene lattice, mass from the CAD solid by default.
        let mut bodies = Vec::new();
        let mut body_info = Vec::new();
        for (i, b) in parsed.body.iter().enumerate() {
            let name = b.name.clone().unwrap_or_else(|| b.shape.clone().or(b.file.clone()).unwrap_or_else(|| format!("body {i}")));
            let berr = |key: &str, message: String| err(at("body", i, key), &format!("body[{i}] ('{name}')"), message);
            check_material(b.density, b.friction).map_err(|(key, m)| berr(key, m))?;
            let path = b.file.as_ref().map(|f| dir.join(f));
            let (mut mesh, report) =
                crate::voxelize::prepare_mesh(path.as_deref(), b.shape.as_deref(), b.unit.as_deref(), b.scale, b.rotate, b.translate)
                    .map_err(|e| berr(if b.file.is_some() { "file" } else { "shape" }, format!("{e:#}")))?;
            if b.on_floor {
                let dz = tmin.z - mesh.bounds().min.z;
                mesh.transform(|p| p + DVec3::new(0.0, 0.0, dz), false);
            }
            let cells =
                crate::voxelize::cells_on_lattice(&mesh, report.watertight, l0, tmin).map_err(|e| berr("file", format!("{e:#}")))?;
            if cells.is_empty() {
                return Err(berr("scale", format!("the body has no particle at spacing {l0} m")));
            }
            let outside = cells
                .iter()
                .any(|c| !interior.contains(tmin + l0 * (DVec3::new(c[0] as f64, c[1] as f64, c[2] as f64) + DVec3::splat(0.5))));
            if outside {
                return Err(berr("translate", "the body is not inside the tank".into()));
            }
            let m = emps_geometry::mesh_mass_properties(&mesh);
            let cad = (m.volume * b.density, m.centre_of_mass, m.inertia_matrix() * b.density);
            let mass_properties = match b.mass_from {
                MassFrom::Cad => Some(cad),
                MassFrom::Particles => None,
            };
            let particle_volume = cells.len() as f64 * l0.powi(3);
            body_info.push(BodyInfo {
                name: name.clone(),
                cad_volume: m.volume,
                particles: cells.len(),
                particle_volume,
                mass: if b.mass_from == MassFrom::Cad { cad.0 } else { particle_volume * b.density },
                mass_from: format!("{:?}", b.mass_from).to_lowercase(),
                mesh: mesh.clone(),
            });
            bodies.push(BodySpec {
                name,
                cells,
                density: b.density,
                mass_properties,
                friction: b.friction,
                velocity: DVec3::from_array(b.velocity),
                angular_velocity: DVec3::from_array(b.angular_velocity),
            });
        }

        // Armour layers: one block voxelised in its own frame (centre of mass at a lattice
        // point), copied with random orientations into the drop region.
        let mut armour = Vec::new();
        let mut armour_info = Vec::new();
        for (i, a) in parsed.armour.iter().enumerate() {
            let name = a.name.clone().unwrap_or_else(|| {
                a.shape
                    .clone()
                    .or(a.file.as_ref().and_then(|f| Path::new(f).file_stem().map(|s| s.to_string_lossy().into_owned())))
                    .unwrap_or_else(|| format!("armour{i}"))
            });
            let aerr = |key: &str, message: String| err(at("armour", i, key), &format!("armour[{i}].{key}"), message);
            check_material(a.density, a.friction).map_err(|(key, m)| aerr(key, m))?;
            if a.count == 0 {
                return Err(aerr("count", "must be at least 1".into()));
            }
            let region = Box3 { min: DVec3::from_array(a.min), max: DVec3::from_array(a.max) };
            if !(region.min.is_finite() && region.max.is_finite()) || region.min.cmpge(region.max).any() {
                return Err(aerr("max", format!("{:?} must be above min {:?} on every axis", a.max, a.min)));
            }
            let air = Box3 { min: tmin, max: DVec3::new(tmax.x, tmax.y, f64::INFINITY) };
            if !air.contains_box(&region, 1e-9) {
                let key = if air.contains(region.min) { "max" } else { "min" };
                return Err(aerr(
                    key,
                    format!("the drop region {:?} to {:?} is not inside the tank {:?} to {:?}", a.min, a.max, t.min, t.max),
                ));
            }
            // The domain reaches up over the drop region.
            top = top.max(region.max.z);
            let path = a.file.as_ref().map(|f| dir.join(f));
            let (mut mesh, report) =
                crate::voxelize::prepare_mesh(path.as_deref(), a.shape.as_deref(), a.unit.as_deref(), a.scale, [0.0; 3], [0.0; 3])
                    .map_err(|e| aerr(if a.file.is_some() { "file" } else { "shape" }, format!("{e:#}")))?;
            let com = emps_geometry::mesh_mass_properties(&mesh).centre_of_mass;
            mesh.transform(|p| p - com, false);
            let m = emps_geometry::mesh_mass_properties(&mesh);
            let cells = crate::voxelize::cells_on_lattice(&mesh, report.watertight, l0, DVec3::splat(-0.5 * l0))
                .map_err(|e| aerr("file", format!("{e:#}")))?;
            if cells.is_empty() {
                return Err(aerr("scale", format!("the block has no particle at spacing {l0} m")));
            }
            let positions: Vec<DVec3> = cells.iter().map(|c| l0 * DVec3::new(c[0] as f64, c[1] as f64, c[2] as f64)).collect();
            let cad = (m.volume * a.density, m.centre_of_mass, m.inertia_matrix() * a.density);
            let mass_properties = (a.mass_from == MassFrom::Cad).then_some(cad);
            let block = RigidBody::new(&name, &positions, 0, l0, a.density, mass_properties, a.friction);
            let blocks = emps_solver::armour::lay(&block, &name, a.count, &region, a.seed, l0).map_err(|e| aerr("count", e.to_string()))?;
            // For display: a lighter surface than the CAD, as for the bodies' (see run.rs).
            let light = mesh.clustered((0.5 * l0).max(mesh.bounds().diagonal() / 80.0));
            for b in &blocks {
                let mut posed = light.clone();
                posed.transform(|p| b.position + b.orientation * p, false);
                body_info.push(BodyInfo {
                    name: b.name.clone(),
                    cad_volume: m.volume,
                    particles: positions.len(),
                    particle_volume: positions.len() as f64 * l0.powi(3),
                    mass: b.mass,
                    mass_from: format!("{:?}", a.mass_from).to_lowercase(),
                    mesh: posed,
                });
            }
            armour_info.push(ArmourInfo {
                name: name.clone(),
                first: bodies.len() + armour.len(),
                count: a.count,
                nominal_size: emps_solver::armour::nominal_size(&block),
                width: region.max.y - region.min.y,
                particles_per_block: positions.len(),
                seed: a.seed,
            });
            armour.extend(blocks);
        }
        let settle = emps_solver::armour::SettleOptions {
            speed: parsed.settle.speed,
            quiet_time: parsed.settle.quiet_time,
            max_time: parsed.settle.max_time,
        };
        for (key, v) in [("speed", settle.speed), ("quiet_time", settle.quiet_time), ("max_time", settle.max_time)] {
            if !(v.is_finite() && v > 0.0) {
                return Err(err(at("settle", 0, key), &format!("settle.{key}"), format!("must be a positive number, got {v}")));
            }
        }
        if bodies.len() + armour.len() + gates.len() > 65534 {
            return Err(err(
                at("armour", 0, "count"),
                "armour[0].count",
                format!("{} bodies and moving walls are more than 65534", bodies.len() + armour.len() + gates.len()),
            ));
        }

        let g = DVec3::from_array(s.gravity);
        let water_top = fluids.iter().map(|b| b.max.z).fold(tmin.z + l0, f64::max);
        let u_max = s.max_speed.unwrap_or_else(|| (2.0 * g.length() * (water_top - tmin.z)).sqrt());
        let layers = (t.wall_layers + t.dummy_layers + 3) as f64 * l0;
        let mut domain_min = tmin - DVec3::splat(layers);
        let mut domain_max = DVec3::new(tmax.x + layers, tmax.y + layers, top + (tmax.z - tmin.z) + layers);
        if periodic_y {
            // One period: the tank's width exactly.
            (domain_min.y, domain_max.y) = (tmin.y, tmax.y);
            if !parsed.body.is_empty() {
                return Err(err(at("body", 0, "name"), "body[0]", "rigid bodies in a periodic tank are not supported yet".into()));
            }
            if !parsed.armour.is_empty() {
                return Err(err(at("armour", 0, "count"), "armour[0]", "rigid bodies in a periodic tank are not supported yet".into()));
            }
            for (i, p) in parsed.paddle.iter().enumerate() {
                if matches!(p.direction.as_deref(), Some("+y" | "-y")) {
                    return Err(err(
                        at("paddle", i, "direction"),
                        &format!("paddle[{i}].direction"),
                        "a paddle cannot push along the periodic y axis".into(),
                    ));
                }
            }
        }
        let mut params = Parameters::new(l0, u_max, domain_min, domain_max);
        params.periodic_y = periodic_y;
        params.effective_radius = s.effective_radius;
        params.density = s.density;
        params.viscosity = s.viscosity;
        params.gravity = g;
        params.sound_speed = s.sound_speed.unwrap_or(u_max / s.mach);
        params.collision_distance = s.collision_distance;
        params.restitution = s.restitution;
        params.gradient = s.gradient;
        params.wall_pressure = s.wall_pressure;
        params.wall_slip = s.wall_slip;
        params.artificial_viscosity = s.artificial_viscosity;
        params.density_diffusion = s.density_diffusion.unwrap_or(emps_solver::params::DEFAULT_DENSITY_DIFFUSION);
        params.packing_correction = s.packing_correction;
        params.packing_time = s.packing_time;
        params.fused_diffusion = s.fused_diffusion;
        params.dt = s.dt.unwrap_or_else(|| params.auto_dt());
        params.validate().map_err(|e| {
            // Parameters that are not keys of [simulation] (the domain, the skin) point at the section.
            let key = e.name();
            if matches!(e, emps_solver::ParameterError::DiffusionUnstable { .. }) && s.density_diffusion.is_none() {
                // The default density diffusion is too strong for the dt the case sets.
                return err(
                    at("simulation", 0, "dt"),
                    "simulation.dt",
                    format!(
                        "{e} (density_diffusion is {} by default; set density_diffusion = 0 for the study's summed density)",
                        emps_solver::params::DEFAULT_DENSITY_DIFFUSION
                    ),
                );
            }
            err(at("simulation", 0, key), &format!("simulation.{key}"), e.to_string())
        })?;
        if periodic_y {
            let reach = params.search_reach();
            if tmax.y - tmin.y < 3.0 * reach {
                return Err(err(
                    at("tank", 0, "periodic"),
                    "tank.periodic",
                    format!(
                        "a tank periodic in y must be at least three search reaches wide ({:.4} m, {} spacings); it is {:.4} m",
                        3.0 * reach,
                        (3.0 * reach / l0).ceil(),
                        tmax.y - tmin.y
                    ),
                ));
            }
        }

        let output_interval = parsed.output.interval.unwrap_or(end_time / 50.0);
        if !(output_interval.is_finite() && output_interval > 0.0) {
            return Err(err(at("output", 0, "interval"), "output.interval", format!("must be a positive number, got {output_interval}")));
        }
        let checkpoint_interval = parsed.output.checkpoint_interval.unwrap_or(1.0);
        if !(checkpoint_interval.is_finite() && checkpoint_interval >= 0.0) {
            return Err(err(
                at("output", 0, "checkpoint_interval"),
                "output.checkpoint_interval",
                "must be zero (none) or a positive number".into(),
            ));
        }
        let spec = SceneSpec {
            spacing: l0,
            origin: tmin,
            tank: Some(TankSpec { interior, wall_layers: t.wall_layers, dummy_layers: t.dummy_layers, periodic_y }),
            fluids,
            gates,
            solids,
            bodies,
        };
        Ok(Case {
            file: file.to_path_buf(),
            text: text.clone(),
            body_info,
            parsed,
            params,
            spec,
            end_time,
            output_interval,
            checkpoint_interval,
            damping,
            paddle_info,
            armour,
            armour_info,
            settle,
        })
    }

    /// Builds the particles.
    pub fn build(&self) -> anyhow::Result<(Particles, Vec<Motion>, Vec<RigidBody>, SceneReport)> {
        self.build_with(None)
    }

    /// Builds the particles, with the bodies where an earlier build of this case let them
    /// settle (`known`, from [`Settled::of`]), where it is of the same drop: no settling again.
    pub fn build_with(&self, known: Option<&Settled>) -> anyhow::Result<(Particles, Vec<Motion>, Vec<RigidBody>, SceneReport)> {
        let (mut particles, gates, bodies, mut report) = if self.armour.is_empty() {
            build_scene(&self.spec).map_err(|e| anyhow::anyhow!("{}: {e}", self.file.display()))?
        } else {
            self.settled_scene(known)?
        };
        if self.parsed.simulation.initial_state == InitialState::Hydrostatic {
            report.hydrostatic = Some(hydrostatic(&mut particles, self.spec.origin, &self.params).map_err(|e| {
                let line = locate(&self.text, "simulation", 0, Some("initial_state")).map(|l| format!(":{l}")).unwrap_or_default();
                anyhow::anyhow!("{}{line}: simulation.initial_state: {e}", self.file.display())
            })?);
        }
        Ok((particles, gates, bodies, report))
    }
}

impl Case {
    /// The scene with the armour settled: the walls, obstacles and bodies without the water, the
    /// armour blocks dropped in from their slots, stepped until the bodies rest (every body
    /// moves in this phase; the gates and paddles stand still); then
    /// the scene with its water and the bodies where they came to rest, without the water's
    /// lattice points closer than l0 to a body particle (counted with the overlap).
    fn settled_scene(&self, known: Option<&Settled>) -> anyhow::Result<(Particles, Vec<Motion>, Vec<RigidBody>, SceneReport)> {
        use emps_solver::armour::{place_bodies, settle, Clearance};
        let file = self.file.display();
        let l0 = self.params.spacing;
        let (mut particles, gates, mut bodies, _) = emps_solver::build_dry_scene(&self.spec).map_err(|e| anyhow::anyhow!("{file}: {e}"))?;
        let first = bodies.len();
        bodies.extend(self.armour.iter().cloned());
        place_bodies(&mut particles, &mut bodies, first, l0, Clearance::Refuse).map_err(|e| {
            let line = locate(&self.text, "armour", 0, Some("min")).map(|l| format!(":{l}")).unwrap_or_default();
            anyhow::anyhow!("{file}{line}: armour: {e}")
        })?;
        let drop_poses: Vec<(DVec3, glam::DQuat)> = bodies.iter().map(|b| (b.position, b.orientation)).collect();
        let known = known.filter(|k| k.drop == drop_poses && k.rest.len() == drop_poses.len() && k.springs.len() == drop_poses.len());
        let old_first: Vec<u32> = bodies.iter().map(|b| b.first_id).collect();
        let (mut bodies, settled) = match known {
            Some(k) => {
                for (b, &(x, q)) in bodies.iter_mut().zip(&k.rest) {
                    (b.position, b.orientation) = (x, q);
                }
                (bodies, (k.report, Particles::default()))
            }
            None => {
                // Gates and paddles stand still while the blocks settle.
                let still = gates.iter().map(|_| Motion::Gate(Gate { velocity: DVec3::ZERO, start_time: 0.0, travel: 0.0 })).collect();
                let mut dry =
                    emps_solver::Simulation::new(self.params, particles, still, bodies).map_err(|e| anyhow::anyhow!("{file}: {e}"))?;
                dry.tank = self.spec.tank.map(|t| t.interior);
                let settled = settle(&mut dry, &self.settle)
                    .map_err(|e| anyhow::anyhow!("{file}: the armour's settling phase in air failed: {e}"))?;
                let dry_now = std::mem::take(&mut dry.state.particles);
                (std::mem::take(&mut dry.state.bodies), (settled, dry_now))
            }
        };
        let wet = SceneSpec { bodies: Vec::new(), ..self.spec.clone() };
        let (mut particles, gates, _, mut report) =
            if wet.fluids.is_empty() { emps_solver::build_dry_scene(&wet) } else { build_scene(&wet) }
                .map_err(|e| anyhow::anyhow!("{file}: {e}"))?;
        let removed =
            place_bodies(&mut particles, &mut bodies, 0, l0, Clearance::RemoveFluid).map_err(|e| anyhow::anyhow!("{file}: {e}"))?;
        // The friction that held the blocks at the end of the settling phase goes on holding them.
        let (settled, dry_now) = settled;
        match known {
            Some(k) => {
                for (b, s) in bodies.iter_mut().zip(&k.springs) {
                    b.springs = s.clone();
                }
            }
            None => emps_solver::armour::carry_springs(&mut bodies, &old_first, &dry_now, &particles),
        }
        report.fluid_overlap_removed += removed;
        report.counts = particles.counts();
        report.settle = Some(settled);
        report.drop_poses = drop_poses;
        Ok((particles, gates, bodies, report))
    }
}

/// Where a case's bodies settled, kept in the output folder (`settled.json`) so that a resumed
/// run builds its scene without settling again.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct Settled {
    /// Every body's pose before the settling phase and after it.
    pub drop: Vec<(DVec3, glam::DQuat)>,
    pub rest: Vec<(DVec3, glam::DQuat)>,
    /// Their contact springs as carried into the scene with water.
    pub springs: Vec<Vec<emps_solver::TangentialSpring>>,
    pub report: emps_solver::armour::SettleReport,
}

impl Settled {
    /// From a build's report and bodies (None without a settling phase).
    pub fn of(report: &SceneReport, bodies: &[RigidBody]) -> Option<Settled> {
        Some(Settled {
            drop: report.drop_poses.clone(),
            rest: bodies.iter().map(|b| (b.position, b.orientation)).collect(),
            springs: bodies.iter().map(|b| b.springs.clone()).collect(),
            report: report.settle?,
        })
    }
}

/// The case's instruments, checked against the built scene, with their definitions for the
/// summary (see docs/case-file.md).
pub struct Instruments {
    pub list: Vec<emps_io::instruments::Instrument>,
    pub definitions: Vec<serde_json::Value>,
}

impl Case {
    fn error_at(&self, section: &str, index: usize, key: &str, message: String) -> CaseError {
        CaseError {
            file: self.file.display().to_string(),
            line: locate(&self.text, section, index, Some(key)),
            path: format!("{section}[{index}].{key}"),
            message,
        }
    }

    /// Validates the instruments against the scene built from this case (before any step).
    pub fn instruments(&self, particles: &Particles, report: &SceneReport, bodies: &[RigidBody]) -> Result<Instruments, CaseError> {
        use emps_io::instruments::{Face, Footprint, Instrument, Measure, Mount, Part};
        use emps_solver::Kind;
        use serde_json::json;
        let c = &self.parsed;
        let l0 = self.params.spacing;
        let re = self.params.re();
        let dt = self.params.dt;
        let interior = self.spec.tank.map(|t| t.interior).unwrap_or(Box3 { min: DVec3::ZERO, max: DVec3::ZERO });
        let mut list = Vec::new();
        let mut definitions = Vec::new();
        let mut names = std::collections::HashSet::new();
        let every = |section: &str, i: usize, interval: Option<f64>| -> Result<u64, CaseError> {
            match interval {
                None => Ok(1),
                Some(v) if v.is_finite() && v > 0.0 => Ok(((v / dt).round() as u64).max(1)),
                Some(v) => Err(self.error_at(section, i, "interval", format!("must be a positive number of seconds, got {v}"))),
            }
        };
        let mut name_of = |section: &str, i: usize, name: &Option<String>, default: String| -> Result<String, CaseError> {
            let n = name.clone().unwrap_or(default);
            if n.is_empty() || !n.chars().all(|ch| ch.is_ascii_alphanumeric() || "_-.".contains(ch)) || n.starts_with('.') {
                return Err(self.error_at(
                    section,
                    i,
                    "name",
                    format!("'{n}' must be letters, digits, '_', '-' or '.' (it names the file instruments/NAME.csv)"),
                ));
            }
            if !names.insert(n.clone()) {
                return Err(self.error_at(section, i, "name", format!("'{n}' names another instrument already")));
            }
            Ok(n)
        };
        let positive = |section: &str, i: usize, key: &str, v: Option<f64>, default: f64| -> Result<f64, CaseError> {
            match v {
                None => Ok(default),
                Some(v) if v.is_finite() && v > 0.0 => Ok(v),
                Some(v) => Err(self.error_at(section, i, key, format!("must be a positive number in metres, got {v}"))),
            }
        };
        let body_index = |section: &str, i: usize, name: &str| -> Result<usize, CaseError> {
            bodies.iter().position(|b| b.name == name).ok_or_else(|| {
                let known: Vec<&str> = bodies.iter().map(|b| b.name.as_str()).collect();
                self.error_at(section, i, "body", format!("no body is named '{name}' (the case has {known:?})"))
            })
        };
        let nearest = |x: DVec3, keep: &dyn Fn(usize) -> bool| -> f64 {
            (0..particles.len()).filter(|&k| keep(k)).map(|k| particles.pos[k].distance(x)).fold(f64::INFINITY, f64::min)
        };
        let inside = |x: DVec3, tol: f64| x.is_finite() && interior.contains_box(&Box3 { min: x, max: x }, tol);

        for (i, g) in c.gauge.iter().enumerate() {
            let name = name_of("gauge", i, &g.name, format!("gauge_{i}"))?;
            let [x, y] = g.position;
            if !inside(DVec3::new(x, y, interior.min.z), 1e-9) {
                return Err(self.error_at(
                    "gauge",
                    i,
                    "position",
                    format!("({x}, {y}) is not over the tank's floor ({:?} to {:?})", interior.min.to_array(), interior.max.to_array()),
                ));
            }
            let radius = positive("gauge", i, "radius", g.radius, 1.5 * l0)?;
            let every = every("gauge", i, g.interval)?;
            definitions.push(json!({ "name": name, "kind": "gauge", "position": [x, y], "radius": radius, "every_steps": every,
                "columns": "level: free surface above the tank floor (m); depth: water over the bed under the gauge (m)" }));
            list.push(Instrument { name, measure: Measure::Gauge { x, y, radius, floor: interior.min.z }, every });
        }
        for (i, f) in c.front.iter().enumerate() {
            let name = name_of("front", i, &f.name, format!("front_{i}"))?;
            let [x, y] = f.start;
            if !inside(DVec3::new(x, y, interior.min.z), 1e-9) {
                return Err(self.error_at(
                    "front",
                    i,
                    "start",
                    format!("({x}, {y}) is not over the tank's floor ({:?} to {:?})", interior.min.to_array(), interior.max.to_array()),
                ));
            }
            let dir = match f.direction.as_deref().unwrap_or("+x") {
                "+x" => glam::DVec2::X,
                "-x" => -glam::DVec2::X,
                "+y" => glam::DVec2::Y,
                "-y" => -glam::DVec2::Y,
                other => {
                    return Err(self.error_at("front", i, "direction", format!("'{other}' is not one of \"+x\", \"-x\", \"+y\", \"-y\"")))
                }
            };
            // The line runs to the tank's wall.
            let length = match (dir.x, dir.y) {
                (a, _) if a > 0.0 => interior.max.x - x,
                (a, _) if a < 0.0 => x - interior.min.x,
                (_, b) if b > 0.0 => interior.max.y - y,
                _ => y - interior.min.y,
            };
            let radius = positive("front", i, "radius", f.radius, 1.5 * l0)?;
            let threshold = positive("front", i, "threshold", f.threshold, 0.5 * l0)?;
            let every = every("front", i, f.interval)?;
            definitions.push(json!({ "name": name, "kind": "front", "start": [x, y], "direction": f.direction.as_deref().unwrap_or("+x"),
                "radius": radius, "threshold": threshold, "every_steps": every,
                "columns": "front: coordinate of the front along the direction (m); distance: from the start (m); depth: water depth at the last wet gauge (m)" }));
            list.push(Instrument {
                name,
                measure: Measure::Front { start: glam::DVec2::new(x, y), dir, length, radius, threshold, floor: interior.min.z },
                every,
            });
        }
        for (i, s) in c.pressure_sensor.iter().enumerate() {
            let name = name_of("pressure_sensor", i, &s.name, format!("sensor_{i}"))?;
            let x = DVec3::from_array(s.position);
            if !inside(x, 0.5 * l0) {
                return Err(self.error_at("pressure_sensor", i, "position", format!("{:?} is outside the tank", s.position)));
            }
            let diameter = positive("pressure_sensor", i, "diameter", s.diameter, l0)?;
            let every = every("pressure_sensor", i, s.interval)?;
            let gate_count = c.gate.len();
            if s.gate.is_some() && s.paddle.is_some() {
                return Err(self.error_at("pressure_sensor", i, "paddle", "give gate or paddle, not both".into()));
            }
            if let Some(k) = s.paddle {
                if k >= c.paddle.len() {
                    return Err(self.error_at(
                        "pressure_sensor",
                        i,
                        "paddle",
                        format!("the case has {} paddles (numbered from 0)", c.paddle.len()),
                    ));
                }
            }
            let moving = s.gate.or(s.paddle.map(|k| gate_count + k));
            let what = |g: usize| if g < gate_count { format!("gate {g}") } else { format!("paddle {}", g - gate_count) };
            let (mount, on) = match (&s.body, moving) {
                (Some(_), Some(_)) => {
                    return Err(self.error_at("pressure_sensor", i, "gate", "give body or gate (or paddle), not both".into()))
                }
                (Some(b), None) => {
                    let k = body_index("pressure_sensor", i, b)?;
                    let group = (k + 1) as u16;
                    let d = nearest(x, &|j| particles.kind[j] == Kind::Rigid && particles.group[j] == group);
                    if d > l0 {
                        return Err(self.error_at(
                            "pressure_sensor",
                            i,
                            "position",
                            format!(
                                "{:?} is not on the surface of body '{b}' (its nearest particle is {d:.4} m away; at most l0 = {l0} m)",
                                s.position
                            ),
                        ));
                    }
                    let body = &bodies[k];
                    (Mount::Body(k, body.orientation.inverse() * (x - body.position)), format!("body '{b}'"))
                }
                (None, Some(g)) => {
                    if s.gate.is_some() && g >= gate_count {
                        return Err(self.error_at(
                            "pressure_sensor",
                            i,
                            "gate",
                            format!("the case has {gate_count} gates (numbered from 0)"),
                        ));
                    }
                    let group = (g + 1) as u16;
                    let d = nearest(x, &|j| !particles.kind[j].moves_freely() && particles.group[j] == group);
                    if d > l0 {
                        return Err(self.error_at(
                            "pressure_sensor",
                            i,
                            "position",
                            format!("{:?} is not on {} (its nearest particle is {d:.4} m away; at most l0 = {l0} m)", s.position, what(g)),
                        ));
                    }
                    (Mount::Gate(g, x), what(g))
                }
                (None, None) => {
                    let d = nearest(x, &|j| particles.kind[j] == Kind::Wall && particles.group[j] == 0);
                    if d > l0 {
                        return Err(self.error_at("pressure_sensor", i, "position", format!("{:?} is on no surface: the nearest wall particle is {d:.4} m away (at most l0 = {l0} m); put it on a tank face or an obstacle, or give body or gate", s.position)));
                    }
                    (Mount::Fixed(x), "tank or obstacle".to_string())
                }
            };
            let radius = re.max(0.5 * diameter + l0);
            let face = if let Mount::Fixed(_) = mount {
                Face::ALL
                    .iter()
                    .map(|&(f, _)| (f, (x - f.plane_point(&interior)).dot(f.outward()).abs()))
                    .filter(|&(_, d)| d <= 0.5 * l0)
                    .min_by(|a, b| a.1.total_cmp(&b.1))
                    .map(|(f, _)| f)
            } else {
                None
            };
            let footprint = match s.estimator.as_deref() {
                None | Some("load") => {
                    face.and_then(|f| Footprint::on_face(particles, f, interior, x, (0.5 * diameter).max(0.75 * l0), l0))
                }
                Some("fluid") => None,
                Some(other) => {
                    return Err(self.error_at("pressure_sensor", i, "estimator", format!("'{other}' is not \"load\" or \"fluid\"")))
                }
            };
            if s.estimator.as_deref() == Some("load") && footprint.is_none() {
                return Err(self.error_at(
                    "pressure_sensor",
                    i,
                    "estimator",
                    "\"load\" needs the sensor on a tank face (within l0 / 2 of it)".into(),
                ));
            }
            let window = match s.average {
                None => 0,
                Some(v) if v.is_finite() && v > 0.0 => ((v / dt).round() as usize).max(1),
                Some(v) => {
                    return Err(self.error_at("pressure_sensor", i, "average", format!("must be a positive number of seconds, got {v}")))
                }
            };
            definitions.push(json!({ "name": name, "kind": "pressure_sensor", "position": s.position, "diameter": diameter, "on": on, "reach": radius, "every_steps": every, "average_steps": window,
                "estimator": match &footprint { Some(f) => format!("load per area on tank face {:?}: the fluid's pressure force on the face's particles within {:.4} m along the face, over {:.3e} m^2", f.face, f.radius, f.area), None => "fluid: Wendland-weighted mean of the fluid pressures within the reach, each carried to the sensor with rho0 g dz".into() } }));
            list.push(Instrument { name, measure: Measure::Sensor { mount, radius, footprint, window }, every });
        }
        for (i, s) in c.probe.iter().enumerate() {
            let name = name_of("probe", i, &s.name, format!("probe_{i}"))?;
            let x = DVec3::from_array(s.position);
            if !inside(x, 1e-9) {
                return Err(self.error_at("probe", i, "position", format!("{:?} is outside the tank", s.position)));
            }
            let radius = positive("probe", i, "radius", s.radius, re)?;
            let every = every("probe", i, s.interval)?;
            definitions.push(json!({ "name": name, "kind": "probe", "position": s.position, "radius": radius, "every_steps": every }));
            list.push(Instrument { name, measure: Measure::Probe { position: x, radius }, every });
        }
        for (i, s) in c.load.iter().enumerate() {
            let name = name_of("load", i, &s.name, format!("load_{i}"))?;
            let every = every("load", i, s.interval)?;
            let given = [s.face.is_some(), s.gate.is_some(), s.paddle.is_some(), s.obstacle.is_some(), s.body.is_some()]
                .iter()
                .filter(|b| **b)
                .count();
            if given != 1 {
                return Err(self.error_at("load", i, "face", "give exactly one of face, gate, paddle, obstacle or body".into()));
            }
            let gate_count = c.gate.len();
            if let Some(k) = s.paddle {
                if k >= c.paddle.len() {
                    return Err(self.error_at("load", i, "paddle", format!("the case has {} paddles (numbered from 0)", c.paddle.len())));
                }
            }
            let about = match s.about {
                Some(a) if DVec3::from_array(a).is_finite() => Some(DVec3::from_array(a)),
                Some(a) => return Err(self.error_at("load", i, "about", format!("{a:?} must be finite"))),
                None => None,
            };
            let centre_of = |keep: &dyn Fn(usize) -> bool| {
                let (sum, n) =
                    (0..particles.len()).filter(|&k| keep(k)).fold((DVec3::ZERO, 0usize), |a, k| (a.0 + particles.pos[k], a.1 + 1));
                sum / n.max(1) as f64
            };
            let (measure, on) = if let Some(f) = &s.face {
                let Some(&(face, _)) = Face::ALL.iter().find(|(_, n)| n == f) else {
                    return Err(self.error_at("load", i, "face", format!("'{f}' is not one of floor, x_min, x_max, y_min, y_max")));
                };
                if self.params.periodic_y && matches!(face, Face::YMin | Face::YMax) {
                    return Err(self.error_at("load", i, "face", format!("the tank is periodic in y: it has no face {f}")));
                }
                let (lo, hi) = (interior.min, interior.max);
                let mid = 0.5 * (lo + hi);
                let centre = match face {
                    Face::Floor => DVec3::new(mid.x, mid.y, lo.z),
                    Face::XMin => DVec3::new(lo.x, mid.y, mid.z),
                    Face::XMax => DVec3::new(hi.x, mid.y, mid.z),
                    Face::YMin => DVec3::new(mid.x, lo.y, mid.z),
                    Face::YMax => DVec3::new(mid.x, hi.y, mid.z),
                };
                (Measure::WallLoad { part: Part::Face(face, interior), about: about.unwrap_or(centre) }, format!("tank face {f}"))
            } else if let Some(g) = s.gate.or(s.paddle.map(|k| gate_count + k)) {
                if s.gate.is_some() && g >= gate_count {
                    return Err(self.error_at("load", i, "gate", format!("the case has {gate_count} gates (numbered from 0)")));
                }
                let group = (g + 1) as u16;
                let centre = centre_of(&|k| !particles.kind[k].moves_freely() && particles.group[k] == group);
                let on = if g < gate_count { format!("gate {g}") } else { format!("paddle {}", g - gate_count) };
                (Measure::WallLoad { part: Part::Gate(g), about: about.unwrap_or(centre) }, on)
            } else if let Some(o) = s.obstacle {
                let Some(ids) = report.solid_ids.get(o) else {
                    return Err(self.error_at(
                        "load",
                        i,
                        "obstacle",
                        format!("the case has {} obstacles (numbered from 0)", report.solid_ids.len()),
                    ));
                };
                let mut ids = ids.clone();
                ids.sort_unstable();
                let centre = centre_of(&|k| ids.binary_search(&particles.id[k]).is_ok());
                (Measure::WallLoad { part: Part::Ids(ids), about: about.unwrap_or(centre) }, format!("obstacle {o}"))
            } else {
                let b = s.body.clone().unwrap_or_default();
                let k = body_index("load", i, &b)?;
                if about.is_some() {
                    return Err(self.error_at("load", i, "about", "a body's moments are about its centre of mass; leave about out".into()));
                }
                (Measure::BodyLoad { body: k }, format!("body '{b}'"))
            };
            let about = match &measure {
                Measure::WallLoad { about, .. } => json!(about.to_array()),
                _ => json!("centre of mass"),
            };
            definitions.push(json!({ "name": name, "kind": "load", "on": on, "about": about, "every_steps": every }));
            list.push(Instrument { name, measure, every });
        }
        Ok(Instruments { list, definitions })
    }
}
