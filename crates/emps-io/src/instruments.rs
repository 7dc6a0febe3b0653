//! The instruments observer: samples each instrument of a case at its own interval (in steps)
//! and appends a row to its CSV file (`instruments/NAME.csv`). What is measured, and how, is in
//! [`emps_solver::instruments`]; this module only schedules and writes.

use std::path::Path;

use emps_solver::instruments::{front, point_value, wall_load, water_level};
use emps_solver::scene::Box3;
use emps_solver::{Kind, Simulation};
use glam::DVec3;

use crate::series::SeriesFile;
use crate::IoError;

/// A face of the tank, by the side of the interior it bounds.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Face {
    Floor,
    XMin,
    XMax,
    YMin,
    YMax,
}

impl Face {
    pub const ALL: [(Face, &'static str); 5] =
        [(Face::Floor, "floor"), (Face::XMin, "x_min"), (Face::XMax, "x_max"), (Face::YMin, "y_min"), (Face::YMax, "y_max")];

    /// The face whose wall a tank particle at `x` belongs to (None inside the interior: an
    /// obstacle). Particles below the floor belong to it; corner columns to the x faces.
    pub fn of(x: DVec3, interior: &Box3) -> Option<Face> {
        if x.z < interior.min.z {
            Some(Face::Floor)
        } else if x.x < interior.min.x {
            Some(Face::XMin)
        } else if x.x > interior.max.x {
            Some(Face::XMax)
        } else if x.y < interior.min.y {
            Some(Face::YMin)
        } else if x.y > interior.max.y {
            Some(Face::YMax)
        } else {
            None
        }
    }
}

impl Face {
    /// A point of the face's plane.
    pub fn plane_point(self, interior: &Box3) -> DVec3 {
        if self.outward().max_element() > 0.0 {
            interior.max
        } else {
            interior.min
        }
    }

    /// The unit normal out of the water, into the wall.
    pub fn outward(self) -> DVec3 {
        match self {
            Face::Floor => -DVec3::Z,
            Face::XMin => -DVec3::X,
            Face::XMax => DVec3::X,
            Face::YMin => -DVec3::Y,
            Face::YMax => DVec3::Y,
        }
    }
}

/// The patch of a tank face a sensor reads as a load per area: the fixed wall and dummy
/// particles behind the face's plane whose distance from the sensor along the face is below
/// `radius` (a particle of the tank's edges beyond the face counts where the face ends: it
/// carries part of the push of the water in the corner); `area` is the face area they stand for (l0^2 per column), `[lo, hi]` their box.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Footprint {
    pub face: Face,
    pub interior: Box3,
    pub centre: DVec3,
    pub radius: f64,
    pub area: f64,
    pub lo: DVec3,
    pub hi: DVec3,
}

impl Footprint {
    /// The patch of face `face` around `centre` (a point on the face) within `radius` along the
    /// face, from the particles at t = 0; None when no wall column of the face lies that close.
    pub fn on_face(p: &emps_solver::Particles, face: Face, interior: Box3, centre: DVec3, radius: f64, l0: f64) -> Option<Footprint> {
        let n = face.outward();
        let behind = |x: DVec3| (x - face.plane_point(&interior)).dot(n) > 0.0;
        let (mut lo, mut hi, mut columns) = (DVec3::INFINITY, DVec3::NEG_INFINITY, 0usize);
        for i in 0..p.len() {
            if p.kind[i].moves_freely() || p.group[i] != 0 || !behind(p.pos[i]) {
                continue;
            }
            // Along the face, a corner particle counts where the face ends.
            let q = p.pos[i].clamp(interior.min, interior.max);
            let d = q - centre;
            if (d - d.dot(n) * n).length_squared() < radius * radius {
                lo = lo.min(p.pos[i]);
                hi = hi.max(p.pos[i]);
                // The first layer behind the face, within the face, stands for a column of area l0^2.
                let in_face = (p.pos[i] - q - (p.pos[i] - q).dot(n) * n).length_squared() == 0.0;
                if p.kind[i] == Kind::Wall && in_face && (p.pos[i] - face.plane_point(&interior)).dot(n) < l0 {
                    columns += 1;
                }
            }
        }
        (columns > 0).then_some(Footprint { face, interior, centre, radius, area: columns as f64 * l0 * l0, lo, hi })
    }

    /// Whether particle i is part of the patch.
    pub fn holds(&self, sim: &Simulation, i: usize) -> bool {
        let p = &sim.state.particles;
        let n = self.face.outward();
        if p.kind[i].moves_freely() || p.group[i] != 0 || (p.pos[i] - self.face.plane_point(&self.interior)).dot(n) <= 0.0 {
            return false;
        }
        let d = p.pos[i].clamp(self.interior.min, self.interior.max) - self.centre;
        (d - d.dot(n) * n).length_squared() < self.radius * self.radius
    }
}

/// Where a point instrument is: fixed, or carried by a gate, a paddle or a body.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Mount {
    Fixed(DVec3),
    /// Moving wall (gate or paddle) number and the position at t = 0.
    Gate(usize, DVec3),
    /// Body number and the offset in the body's frame from its centre of mass.
    Body(usize, DVec3),
}

impl Mount {
    pub fn position(&self, sim: &Simulation) -> DVec3 {
        match *self {
            Mount::Fixed(x) => x,
            Mount::Gate(g, x) => sim.state.moving[g].position(x, sim.state.step, sim.params.dt),
            Mount::Body(b, q) => {
                let body = &sim.state.bodies[b];
                body.position + body.orientation * q
            }
        }
    }
}

/// Which wall particles a load sums over.
#[derive(Clone, Debug, PartialEq)]
pub enum Part {
    /// A face of the tank (its wall and dummy layers).
    Face(Face, Box3),
    /// Moving wall (gate or paddle) number.
    Gate(usize),
    /// The particles with these ids (sorted): an obstacle.
    Ids(Vec<u32>),
}

/// What an instrument measures.
#[derive(Clone, Debug, PartialEq)]
pub enum Measure {
    /// Water level at (x, y): columns level (surface above the tank floor) and depth (over the bed).
    Gauge { x: f64, y: f64, radius: f64, floor: f64 },
    /// The water's front along a line from `start` in the unit direction `dir`, at most `length`
    /// far (see `emps_solver::instruments::front`).
    Front { start: glam::DVec2, dir: glam::DVec2, length: f64, radius: f64, threshold: f64, floor: f64 },
    /// Pressure at a point on a surface: on a tank face (`footprint`), the fluid's load on the
    /// face's particles around it per area; elsewhere the fluid's pressure averaged over a reach
    /// (see `point_value`). With `window` > 0 also the mean of its values at the last `window`
    /// steps (sampled every step).
    Sensor { mount: Mount, radius: f64, footprint: Option<Footprint>, window: usize },
    /// Pressure and velocity at a point in the water.
    Probe { position: DVec3, radius: f64 },
    /// Force and moment of the fluid on walls, about a point.
    WallLoad { part: Part, about: DVec3 },
    /// Fluid force and moment (about the centre of mass) on a body, and the contact's.
    BodyLoad { body: usize },
}

impl Measure {
    /// Column names (with units) after the time.
    pub fn columns(&self) -> Vec<&'static str> {
        match self {
            Measure::Gauge { .. } => vec!["level [m]", "depth [m]"],
            Measure::Front { .. } => vec!["front [m]", "distance [m]", "depth [m]"],
            Measure::Sensor { window: 0, .. } => vec!["pressure [Pa]", "x [m]", "y [m]", "z [m]"],
            Measure::Sensor { .. } => vec!["pressure [Pa]", "x [m]", "y [m]", "z [m]", "pressure_mean [Pa]"],
            Measure::Probe { .. } => vec!["pressure [Pa]", "vx [m/s]", "vy [m/s]", "vz [m/s]", "wet"],
            Measure::WallLoad { .. } => vec!["fx [N]", "fy [N]", "fz [N]", "mx [N m]", "my [N m]", "mz [N m]"],
            Measure::BodyLoad { .. } => vec![
                "fx [N]",
                "fy [N]",
                "fz [N]",
                "mx [N m]",
                "my [N m]",
                "mz [N m]",
                "contact_fx [N]",
                "contact_fy [N]",
                "contact_fz [N]",
                "contact_mx [N m]",
                "contact_my [N m]",
                "contact_mz [N m]",
            ],
        }
    }
}

/// One instrument of a case.
#[derive(Clone, Debug, PartialEq)]
pub struct Instrument {
    /// Also the file name: `instruments/NAME.csv`.
    pub name: String,
    pub measure: Measure,
    /// Steps between samples (1: every step). Samples fall on the steps divisible by it.
    pub every: u64,
}

/// Whether any of `instruments` reads the state at `step`: one due then, or an averaging sensor
/// (sampled every step).
pub fn due<'a>(instruments: impl IntoIterator<Item = &'a Instrument>, step: u64) -> bool {
    instruments.into_iter().any(|i| step.is_multiple_of(i.every) || matches!(i.measure, Measure::Sensor { window: 1.., .. }))
}

/// The boxes `(lo, hi)` holding every particle that the instruments sampled at `step` read
/// (those due then, and the averaging sensors), for a split run to gather only those; None where
/// one of them reads particles that no box bounds beforehand (a load on a gate, paddle or
/// obstacle). Computed from
/// what every rank holds alike (the instruments, the bodies' and gates' poses, the parameters).
pub fn support(instruments: &[Instrument], step: u64, sim: &Simulation) -> Option<Vec<(DVec3, DVec3)>> {
    let p = &sim.params;
    // Two search reaches: the particles a point's neighbours see, and how far any moved since
    // the grid was built.
    let m = 2.0 * p.search_reach();
    let tall = |x: f64, y: f64, r: f64| (DVec3::new(x - r, y - r, f64::NEG_INFINITY), DVec3::new(x + r, y + r, f64::INFINITY));
    let mut out = Vec::new();
    for ins in instruments {
        let averaging = matches!(ins.measure, Measure::Sensor { window: 1.., .. });
        if !step.is_multiple_of(ins.every) && !averaging {
            continue;
        }
        match &ins.measure {
            Measure::Gauge { x, y, radius, .. } => out.push(tall(*x, *y, radius + m)),
            Measure::Front { start, dir, length, radius, .. } => {
                let end = *start + *dir * *length;
                let (lo, hi) = (start.min(end), start.max(end));
                let r = radius + m;
                out.push((DVec3::new(lo.x - r, lo.y - r, f64::NEG_INFINITY), DVec3::new(hi.x + r, hi.y + r, f64::INFINITY)));
            }
            Measure::Sensor { footprint: Some(f), .. } => out.push((f.lo - DVec3::splat(m), f.hi + DVec3::splat(m))),
            Measure::Sensor { mount, radius, footprint: None, .. } => {
                let x = mount.position(sim);
                out.push((x - DVec3::splat(radius + m), x + DVec3::splat(radius + m)));
            }
            Measure::Probe { position, radius } => out.push((*position - DVec3::splat(radius + m), *position + DVec3::splat(radius + m))),
            // A tank face: everything within reach of its plane and behind it.
            Measure::WallLoad { part: Part::Face(face, interior), .. } => {
                let (mut lo, mut hi) = (DVec3::NEG_INFINITY, DVec3::INFINITY);
                match face {
                    Face::Floor => hi.z = interior.min.z + m,
                    Face::XMin => hi.x = interior.min.x + m,
                    Face::XMax => lo.x = interior.max.x - m,
                    Face::YMin => hi.y = interior.min.y + m,
                    Face::YMax => lo.y = interior.max.y - m,
                }
                out.push((lo, hi));
            }
            // Gates, paddles and obstacles: wherever their particles went.
            Measure::WallLoad { .. } => return None,
            Measure::BodyLoad { .. } => {}
        }
    }
    Some(out)
}

/// Samples and writes the instruments.
pub struct InstrumentObserver {
    instruments: Vec<(Instrument, SeriesFile)>,
    /// Per instrument, the bounding box of its wall part, and the grid rebuild count it holds for.
    /// A gate's box is kept with the gate's displacement when it was found, and shifted by how
    /// far the gate has moved since.
    members: Vec<Option<(u64, DVec3, DVec3, DVec3)>>,
    values: Vec<f64>,
    /// Per averaging sensor, its values at the last `window` steps.
    history: Vec<std::collections::VecDeque<f64>>,
}

impl InstrumentObserver {
    /// Opens `dir/instruments/NAME.csv` for each instrument: new files, or, when resuming from
    /// the checkpoint of step `resume_step`, the files of the run cut back to that step.
    pub fn new(dir: &Path, instruments: Vec<Instrument>, resume_step: Option<(u64, f64)>) -> Result<InstrumentObserver, IoError> {
        let folder = dir.join("instruments");
        if !instruments.is_empty() {
            std::fs::create_dir_all(&folder).map_err(|source| IoError::Io { path: folder.clone(), source })?;
        }
        let mut out = Vec::new();
        for ins in instruments {
            let path = folder.join(format!("{}.csv", ins.name));
            let mut header = vec!["time [s]".to_string()];
            header.extend(ins.measure.columns().iter().map(|c| c.to_string()));
            let file = match resume_step {
                Some((step, dt)) => SeriesFile::resume(&path, &header, |t| (t / dt).round() as u64 <= step)?,
                None => SeriesFile::create(&path, &header)?,
            };
            out.push((ins, file));
        }
        let n = out.len();
        Ok(InstrumentObserver { instruments: out, members: vec![None; n], values: Vec::new(), history: vec![Default::default(); n] })
    }

    /// What a checkpoint must keep for the run to go on as it would have: the last values of
    /// the averaging sensors (by name).
    pub fn state(&self) -> serde_json::Value {
        let mut m = serde_json::Map::new();
        for ((ins, _), h) in self.instruments.iter().zip(&self.history) {
            if !h.is_empty() {
                m.insert(ins.name.clone(), serde_json::json!(h));
            }
        }
        serde_json::Value::Object(m)
    }

    /// Takes back [`state`](Self::state) from a checkpoint.
    pub fn restore(&mut self, state: &serde_json::Value) {
        for ((ins, _), h) in self.instruments.iter().zip(&mut self.history) {
            if let Ok(v) = serde_json::from_value::<std::collections::VecDeque<f64>>(state[&ins.name].clone()) {
                *h = v;
            }
        }
    }

    pub fn is_empty(&self) -> bool {
        self.instruments.is_empty()
    }

    /// Samples the instruments due at this step.
    /// Whether [`observe`](Self::observe) reads the state at `step` (a split run gathers it
    /// for that step only).
    pub fn due(&self, step: u64) -> bool {
        due(self.instruments.iter().map(|(i, _)| i), step)
    }

    /// The instruments, as given.
    pub fn instruments(&self) -> Vec<Instrument> {
        self.instruments.iter().map(|(i, _)| i.clone()).collect()
    }

    pub fn observe(&mut self, sim: &Simulation) -> Result<(), IoError> {
        let sorts = sim.sorts + sim.extra_sorts;
        for (k, (ins, file)) in self.instruments.iter_mut().enumerate() {
            let due = sim.state.step.is_multiple_of(ins.every);
            let mut reading = None;
            if let Measure::Sensor { mount, radius, footprint, window } = &ins.measure {
                if *window > 0 || due {
                    reading = Some(sensor_pressure(sim, mount, *radius, footprint.as_ref()));
                }
                if let (true, Some(v)) = (*window > 0, reading) {
                    let h = &mut self.history[k];
                    h.push_back(v);
                    while h.len() > *window {
                        h.pop_front();
                    }
                }
            }
            if !due {
                continue;
            }
            self.values.clear();
            match &ins.measure {
                Measure::Gauge { x, y, radius, floor } => {
                    let l = water_level(sim, *x, *y, *radius, *floor);
                    self.values.extend([l.surface - floor, l.depth()]);
                }
                Measure::Front { start, dir, length, radius, threshold, floor } => {
                    let f = front(sim, *start, *dir, *length, *radius, *threshold, *floor);
                    self.values.extend([dir.dot(*start) * (dir.x + dir.y) + f.distance * (dir.x + dir.y), f.distance, f.depth]);
                }
                Measure::Sensor { mount, window, .. } => {
                    let x = mount.position(sim);
                    self.values.extend([reading.unwrap_or_default(), x.x, x.y, x.z]);
                    if *window > 0 {
                        let h = &self.history[k];
                        self.values.push(h.iter().sum::<f64>() / h.len() as f64);
                    }
                }
                Measure::Probe { position, radius } => {
                    let v = point_value(sim, *position, *radius);
                    let u = v.velocity;
                    self.values.extend([v.pressure, u.x, u.y, u.z, if v.weight > 0.0 { 1.0 } else { 0.0 }]);
                }
                Measure::WallLoad { part, about } => {
                    let p = &sim.state.particles;
                    let member = |i: usize| part_holds(part, sim, i);
                    // The part's particles are re-indexed only when the grid is rebuilt (their
                    // box is found again then) and move only with a gate or paddle; the box of
                    // a flap, which turns, is found again at every sample.
                    let shift = |sim: &Simulation| match part {
                        Part::Gate(g) => sim.state.moving[*g].translation(sim.state.step, sim.params.dt),
                        _ => Some(DVec3::ZERO),
                    };
                    let (lo, hi) = match (self.members[k], shift(sim)) {
                        (Some((s, lo, hi, at)), Some(now)) if s == sorts => (lo + now - at, hi + now - at),
                        _ => {
                            let (lo, hi) = (0..p.len())
                                .filter(|&i| member(i))
                                .fold((DVec3::INFINITY, DVec3::NEG_INFINITY), |(a, b), i| (a.min(p.pos[i]), b.max(p.pos[i])));
                            self.members[k] = Some((sorts, lo, hi, shift(sim).unwrap_or_default()));
                            (lo, hi)
                        }
                    };
                    let load = wall_load(sim, lo, hi, member, *about);
                    self.values.extend(load.force.to_array());
                    self.values.extend(load.moment.to_array());
                }
                Measure::BodyLoad { body } => {
                    let b = &sim.state.bodies[*body];
                    for v in [b.fluid_force, b.fluid_torque, b.contact_force, b.contact_torque] {
                        self.values.extend(v.to_array());
                    }
                }
            }
            file.row(sim.time(), &self.values)?;
        }
        Ok(())
    }

    /// Writes every buffered row to its file.
    pub fn flush(&mut self) -> Result<(), IoError> {
        for (_, f) in &mut self.instruments {
            f.flush()?;
        }
        Ok(())
    }
}

/// A pressure sensor's reading (Pa): the load per area on its footprint, or the fluid's
/// pressure carried to the sensor.
fn sensor_pressure(sim: &Simulation, mount: &Mount, radius: f64, footprint: Option<&Footprint>) -> f64 {
    match footprint {
        Some(f) => {
            let load = wall_load(sim, f.lo, f.hi, |i| f.holds(sim, i), f.centre);
            (load.force.dot(f.face.outward()) / f.area).max(0.0)
        }
        None => point_value(sim, mount.position(sim), radius).pressure,
    }
}

/// Whether particle i belongs to the wall part.
fn part_holds(part: &Part, sim: &Simulation, i: usize) -> bool {
    let p = &sim.state.particles;
    if p.kind[i].moves_freely() {
        return false;
    }
    match part {
        Part::Face(face, interior) => p.group[i] == 0 && Face::of(p.pos[i], interior) == Some(*face),
        Part::Gate(g) => p.group[i] as usize == g + 1 && p.kind[i] != Kind::Rigid,
        Part::Ids(ids) => p.group[i] == 0 && ids.binary_search(&p.id[i]).is_ok(),
    }
}
