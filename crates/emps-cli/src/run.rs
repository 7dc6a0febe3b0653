//! `emps run CASE` and `emps check CASE`: the simulation driver. It observes the solver: snapshots,
//! log, checkpoints, progress and the summary are all written here, never inside the physics.

use std::io::IsTerminal;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use clap::Args;
use emps_io::checkpoint::{read_checkpoint, write_checkpoint, Header};
use emps_io::instruments::InstrumentObserver;
use emps_io::series::SeriesFile;
use emps_io::{write_atomic, write_pvd, Field, PointCloud};
use std::sync::Arc;

use emps_solver::{Comm, Particles, RigidBody, Simulation};
use serde_json::json;

use crate::case::{Case, Settled};

#[derive(Args)]
pub struct RunArgs {
    /// Case file (TOML).
    pub case: PathBuf,
    /// Output folder (default: out/<case name>).
    #[arg(long, short)]
    pub output: Option<PathBuf>,
    /// Simulated end time (s), overriding the case's.
    #[arg(long, value_parser = crate::parse_positive, allow_hyphen_values = true)]
    pub end_time: Option<f64>,
    /// Worker threads (default: all cores). Results do not depend on it.
    #[arg(long)]
    pub threads: Option<usize>,
    /// Continue the run whose outputs are in this folder, from its last checkpoint.
    #[arg(long)]
    pub resume: Option<PathBuf>,
    /// No progress display.
    #[arg(long)]
    pub quiet: bool,
    /// Write into an output folder that is not empty, replacing the outputs of an earlier run
    /// there (snapshots, instruments, log, bodies, summary, checkpoints); other files are kept.
    #[arg(long, conflicts_with = "resume")]
    pub force: bool,
    /// Split the case over this many ranks run as threads of this process (the decomposition
    /// that `mpirun -n N` uses with the `mpi` build; results are bitwise the same as one rank).
    #[arg(long)]
    pub ranks: Option<usize>,
}

/// A rank other than 0 of a split run stopped because the run did: rank 0 reports why.
#[derive(Debug)]
pub struct Stopped(pub u8);

impl std::fmt::Display for Stopped {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "stopped with rank 0")
    }
}

impl std::error::Error for Stopped {}

/// Removes what `emps run` writes in `dir` (for `--force`), and nothing else.
fn clear_outputs(dir: &Path) -> Result<()> {
    for sub in ["snapshots", "instruments"] {
        let p = dir.join(sub);
        if p.is_dir() {
            std::fs::remove_dir_all(&p).with_context(|| format!("{}: cannot remove it", p.display()))?;
        }
    }
    for f in
        ["log.csv", "bodies.csv", "armour.csv", "summary.json", "particles.pvd", "checkpoint.bin", "checkpoint_last_good.bin", "case.toml"]
    {
        let p = dir.join(f);
        if p.is_file() {
            std::fs::remove_file(&p).with_context(|| format!("{}: cannot remove it", p.display()))?;
        }
    }
    Ok(())
}

/// A run stopped by a blow-up (its own exit code).
#[derive(Debug)]
pub struct BlowUp(pub String);

impl std::fmt::Display for BlowUp {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.0)
    }
}

impl std::error::Error for BlowUp {}

#[derive(Args)]
pub struct CheckArgs {
    /// Case file (TOML).
    pub case: PathBuf,
}

/// Which particles a snapshot holds.
#[derive(Clone, Copy, PartialEq)]
pub enum Selection {
    All,
    /// Fluid, rigid and gate particles: what moves.
    Moving,
    /// Walls and dummies that never move (written once, as the boundary).
    Static,
}

fn is_static(p: &Particles, i: usize) -> bool {
    !p.kind[i].moves_freely() && p.group[i] == 0
}

/// Snapshot of (a selection of) the particles as VTU, with the particles ordered by id.
/// How snapshots are stored, and n0 for the `number_density_ratio` field.
#[derive(Clone, Copy, Debug)]
pub struct SnapshotFormat {
    pub float64: bool,
    pub compress: bool,
    pub n0: f64,
}

impl SnapshotFormat {
    /// How a file of this run at `time` is stored.
    fn options(&self, time: f64) -> emps_io::VtuOptions {
        emps_io::VtuOptions { float32: !self.float64, compress: self.compress, time: Some(time) }
    }

    fn of(case: &Case, n0: f64) -> SnapshotFormat {
        let o = &case.parsed.output;
        SnapshotFormat { float64: o.precision == crate::case::Precision::Float64, compress: o.compress, n0 }
    }
}

pub fn write_snapshot(path: &Path, p: &Particles, selection: Selection, format: SnapshotFormat, time: f64) -> Result<()> {
    let mut keep: Vec<usize> = (0..p.len())
        .filter(|&i| match selection {
            Selection::All => true,
            Selection::Moving => !is_static(p, i),
            Selection::Static => is_static(p, i),
        })
        .collect();
    keep.sort_by_key(|&i| p.id[i]);
    let points: Vec<[f64; 3]> = keep.iter().map(|&i| p.pos[i].to_array()).collect();
    let vel: Vec<[f64; 3]> = keep.iter().map(|&i| p.vel[i].to_array()).collect();
    let kind: Vec<u8> = keep.iter().map(|&i| p.kind[i] as u8).collect();
    let id: Vec<i32> = keep.iter().map(|&i| p.id[i] as i32).collect();
    let group: Vec<i32> = keep.iter().map(|&i| p.group[i] as i32).collect();
    let pressure: Vec<f64> = keep.iter().map(|&i| p.pressure[i]).collect();
    // n / n0 (n0 is in summary.json): 1 in the bulk of still water, below it at the surface.
    let ratio: Vec<f64> = keep.iter().map(|&i| p.number_density[i] / format.n0).collect();
    let fields = [
        ("kind", Field::U8(&kind)),
        ("velocity", Field::Vec3(&vel)),
        ("pressure", Field::F64(&pressure)),
        ("number_density_ratio", Field::F64(&ratio)),
        ("id", Field::I32(&id)),
        ("group", Field::I32(&group)),
    ];
    emps_io::write_vtu_with(path, &PointCloud { points: &points, fields: &fields }, format.options(time))?;
    Ok(())
}

struct Progress {
    bar: Option<indicatif::ProgressBar>,
    last_line: Instant,
    start: Instant,
}

impl Progress {
    fn new(quiet: bool, total_steps: u64, first: u64) -> Progress {
        let bar = (!quiet && std::io::stderr().is_terminal()).then(|| {
            let b = indicatif::ProgressBar::new(total_steps);
            b.set_style(
                indicatif::ProgressStyle::with_template("{bar:30} t = {msg} | {per_sec} | ETA {eta}")
                    .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
            );
            b.set_position(first);
            b
        });
        Progress { bar, last_line: Instant::now(), start: Instant::now() }
    }

    fn update(&mut self, quiet: bool, sim: &Simulation, end_step: u64, first: u64) {
        if let Some(b) = &self.bar {
            if sim.state.step.is_multiple_of(16) || sim.state.step == end_step {
                b.set_position(sim.state.step);
                b.set_message(format!("{:.4} / {:.4} s", sim.time(), end_step as f64 * sim.params.dt));
            }
        } else if !quiet && self.last_line.elapsed() > Duration::from_secs(5) {
            self.last_line = Instant::now();
            let done = (sim.state.step - first) as f64;
            let rate = done / self.start.elapsed().as_secs_f64();
            let eta = (end_step - sim.state.step) as f64 / rate.max(1e-9);
            eprintln!(
                "t = {:.4} / {:.4} s, step {} / {end_step}, {rate:.0} steps/s, ETA {eta:.0} s",
                sim.time(),
                end_step as f64 * sim.params.dt,
                sim.state.step
            );
        }
    }

    fn finish(&self) {
        if let Some(b) = &self.bar {
            b.finish_and_clear();
        }
    }
}

/// Everything the driver writes, kept together so a resumed run can extend it.
struct Outputs {
    dir: PathBuf,
    /// log.csv, appended at each output.
    log: SeriesFile,
    /// (step, time, snapshot file)
    pvd: Vec<(u64, f64, String)>,
    next_snapshot: u64,
    /// bodies.csv (with bodies), appended at each output.
    bodies: Option<SeriesFile>,
    /// Snapshots hold the walls too (no separate boundary part).
    walls_in_snapshots: bool,
    format: SnapshotFormat,
    /// Each body's CAD surface with its pose at t = 0, drawn at each snapshot's pose (set after
    /// construction; not part of the checkpoint, it comes from the case).
    meshes: Vec<BodyMesh>,
    /// armour.csv (with armour layers): per layer at each output, the blocks moved from where
    /// they settled.
    armour: Option<ArmourFile>,
    /// Per snapshot (its step), per body: the index of the surface file it shows and the pose
    /// that file was written at. A body that has moved by less than [`SAME_SURFACE`] l0 since its
    /// last file was written shows that file again (a block at rest costs nothing more).
    body_files: Vec<BodyFiles>,
}

/// armour.csv with the layers it reports on and every body's pose at t = 0.
type ArmourFile = (SeriesFile, Vec<crate::case::ArmourInfo>, Vec<(glam::DVec3, glam::DQuat)>);

/// A snapshot's step and, per body, the surface file it shows with the pose it was written at
/// (x, y, z, qw, qx, qy, qz).
type BodyFiles = (u64, Vec<(u64, [f64; 7])>);

/// Vertex displacement, as a fraction of l0, below which a body's surface file is shown again:
/// l0 / 100 is below a pixel in any picture of the tank, and a block creeping under sloshing
/// water moves by more than a micrometre between outputs.
const SAME_SURFACE: f64 = 0.01;

/// A body's surface: vertices and triangles as placed at t = 0, when its pose was (x0, q0).
struct BodyMesh {
    x0: glam::DVec3,
    q0: glam::DQuat,
    vertices: Vec<glam::DVec3>,
    triangles: Vec<[u32; 3]>,
}

impl BodyMesh {
    /// The vertices at pose (x, q): x + q q0^-1 (v - x0).
    fn at(&self, x: glam::DVec3, q: glam::DQuat) -> Vec<[f64; 3]> {
        let r = q * self.q0.inverse();
        self.vertices.iter().map(|v| (x + r * (*v - self.x0)).to_array()).collect()
    }
}

impl Outputs {
    fn log_header() -> Vec<String> {
        "time,step,dt,kinetic_energy,potential_energy,max_speed,max_pressure,fluid_out,particles_out".split(',').map(String::from).collect()
    }

    fn armour_header() -> Vec<String> {
        "time,layer,blocks,moved,n_od,max_displacement,mean_displacement,max_rotation_degrees".split(',').map(String::from).collect()
    }

    /// armour.csv, new or (resuming from the checkpoint of `step`) cut back like log.csv, where
    /// the case has armour layers; `initial` holds every body's pose at t = 0.
    fn armour_series(
        dir: &Path,
        layers: &[crate::case::ArmourInfo],
        initial: &[(glam::DVec3, glam::DQuat)],
        resume: Option<(u64, u64, f64)>,
    ) -> Result<Option<ArmourFile>> {
        if layers.is_empty() {
            return Ok(None);
        }
        let path = dir.join("armour.csv");
        let file = match resume {
            None => SeriesFile::create(&path, &Self::armour_header())?,
            Some((step, every, dt)) => SeriesFile::resume(&path, &Self::armour_header(), |t| {
                let s = (t / dt).round() as u64;
                s <= step && s.is_multiple_of(every)
            })?,
        };
        Ok(Some((file, layers.to_vec(), initial.to_vec())))
    }

    fn bodies_header() -> Vec<String> {
        "time,body,name,x,y,z,qw,qx,qy,qz,vx,vy,vz,wx,wy,wz,fluid_fx,fluid_fy,fluid_fz,fluid_tx,fluid_ty,fluid_tz,contact_fx,contact_fy,contact_fz"
            .split(',')
            .map(String::from)
            .collect()
    }

    /// New log.csv and (with bodies) bodies.csv, or, resuming from the checkpoint of `step`,
    /// the run's files cut back to its outputs on the schedule (every `every` steps) up to it.
    fn series(dir: &Path, with_bodies: bool, resume: Option<(u64, u64, f64)>) -> Result<(SeriesFile, Option<SeriesFile>)> {
        let open = |name: &str, header: Vec<String>| -> Result<SeriesFile> {
            let path = dir.join(name);
            Ok(match resume {
                None => SeriesFile::create(&path, &header)?,
                Some((step, every, dt)) => SeriesFile::resume(&path, &header, |t| {
                    let s = (t / dt).round() as u64;
                    s <= step && s.is_multiple_of(every)
                })?,
            })
        };
        let log = open("log.csv", Self::log_header())?;
        let bodies = if with_bodies { Some(open("bodies.csv", Self::bodies_header())?) } else { None };
        Ok((log, bodies))
    }

    fn record(&mut self, sim: &Simulation, snapshots: bool) -> Result<()> {
        let d = sim.diagnostics();
        self.log.rows_text(&format!(
            "{},{},{},{},{},{},{},{},{}\n",
            d.time, d.step, sim.params.dt, d.kinetic_energy, d.potential_energy, d.max_speed, d.max_pressure, d.fluid_out, d.particles_out
        ))?;
        self.log.flush()?;
        if let Some(file) = &mut self.bodies {
            // Through the csv crate, so a body name with a comma or a quote is quoted.
            let mut w = csv::WriterBuilder::new().has_headers(false).from_writer(Vec::new());
            for (b, body) in sim.state.bodies.iter().enumerate() {
                let (x, q, v, wv) = (body.position, body.orientation, body.velocity, body.angular_velocity);
                let (f, t, fc) = (body.fluid_force, body.fluid_torque, body.contact_force);
                let mut record = vec![sim.time().to_string(), b.to_string(), body.name.clone()];
                for value in
                    [x.x, x.y, x.z, q.w, q.x, q.y, q.z, v.x, v.y, v.z, wv.x, wv.y, wv.z, f.x, f.y, f.z, t.x, t.y, t.z, fc.x, fc.y, fc.z]
                {
                    record.push(value.to_string());
                }
                w.write_record(&record).context("bodies.csv")?;
            }
            let rows = String::from_utf8(w.into_inner().context("bodies.csv")?).context("bodies.csv")?;
            file.rows_text(&rows)?;
            file.flush()?;
        }
        if let Some((file, layers, initial)) = &mut self.armour {
            let mut rows = String::new();
            for (k, layer) in layers.iter().enumerate() {
                let m = armour_movement(sim, layer, initial);
                rows += &format!(
                    "{},{k},{},{},{},{},{},{}\n",
                    sim.time(),
                    layer.count,
                    m.moved.len(),
                    m.n_od,
                    m.max_displacement,
                    m.mean_displacement,
                    m.max_rotation.to_degrees()
                );
            }
            file.rows_text(&rows)?;
            file.flush()?;
        }
        if snapshots {
            let name = format!("snapshots/particles_{:05}.vtu", self.next_snapshot);
            write_snapshot(
                &self.dir.join(&name),
                &sim.state.particles,
                if self.walls_in_snapshots { Selection::All } else { Selection::Moving },
                self.format,
                sim.time(),
            )?;
            let mut files = Vec::new();
            for (b, mesh) in self.meshes.iter().enumerate() {
                let body = &sim.state.bodies[b];
                let now = mesh.at(body.position, body.orientation);
                let last = self.body_files.last().and_then(|(_, f)| f.get(b).copied());
                let reuse = last.filter(|(_, pose)| {
                    let (x, q) = (glam::DVec3::new(pose[0], pose[1], pose[2]), glam::DQuat::from_xyzw(pose[4], pose[5], pose[6], pose[3]));
                    let tolerance = SAME_SURFACE * sim.params.spacing;
                    mesh.at(x, q).iter().zip(&now).all(|(a, b)| (0..3).all(|k| (a[k] - b[k]).abs() < tolerance))
                });
                let entry = match reuse {
                    Some(e) => e,
                    None => {
                        let path = self.dir.join(Self::body_file(b, self.next_snapshot));
                        emps_io::write_vtp(&path, &now, &mesh.triangles, self.format.options(sim.time()))?;
                        let (x, q) = (body.position, body.orientation);
                        (self.next_snapshot, [x.x, x.y, x.z, q.w, q.x, q.y, q.z])
                    }
                };
                files.push(entry);
            }
            self.body_files.push((sim.state.step, files));
            self.pvd.push((sim.state.step, sim.time(), name));
            self.next_snapshot += 1;
            self.write_pvd()?;
        }
        Ok(())
    }

    /// Body b's surface at snapshot k.
    fn body_file(b: usize, k: u64) -> String {
        format!("snapshots/body{b}_{k:05}.vtp")
    }

    /// Part 0: what moves, one file per time; part 1: the fixed walls, one file for all times;
    /// part 2 + b: body b's CAD surface at its pose.
    fn write_pvd(&self) -> Result<()> {
        let mut entries = Vec::new();
        for (k, (_, t, f)) in self.pvd.iter().enumerate() {
            entries.push((*t, f.clone(), 0));
            if !self.walls_in_snapshots {
                entries.push((*t, "snapshots/boundary.vtu".to_string(), 1));
            }
            for b in 0..self.meshes.len() {
                let file = self.body_files.get(k).and_then(|(_, f)| f.get(b)).map(|e| e.0).unwrap_or(k as u64);
                entries.push((*t, Self::body_file(b, file), 2 + b as u32));
            }
        }
        write_pvd(&self.dir.join("particles.pvd"), &entries)?;
        Ok(())
    }

    fn state(&self) -> serde_json::Value {
        json!({ "pvd": self.pvd, "next_snapshot": self.next_snapshot, "body_files": self.body_files })
    }

    /// The driver state of a checkpoint, keeping only the outputs on the schedule (every
    /// `every` steps): a run stopped between outputs wrote one extra at its end, which the
    /// uninterrupted run does not have.
    /// log.csv and bodies.csv are cut back the same way on disk (they are not in the checkpoint).
    fn restore(
        dir: &Path,
        v: &serde_json::Value,
        every: u64,
        walls_in_snapshots: bool,
        format: SnapshotFormat,
        resume: (u64, f64, bool),
    ) -> Result<Outputs> {
        let mut pvd: Vec<(u64, f64, String)> = serde_json::from_value(v["pvd"].clone()).context("checkpoint: driver state")?;
        pvd.retain(|e| e.0 % every == 0);
        let (log, bodies) = Self::series(dir, resume.2, Some((resume.0, every, resume.1)))?;
        // Checkpoints from before surfaces were reused: each snapshot its own file.
        let mut body_files: Vec<BodyFiles> = serde_json::from_value(v["body_files"].clone()).unwrap_or_default();
        body_files.retain(|e| e.0.is_multiple_of(every));
        if body_files.len() != pvd.len() {
            body_files = pvd.iter().map(|e| (e.0, Vec::new())).collect();
        }
        let next_snapshot = pvd.len() as u64;
        Ok(Outputs {
            dir: dir.to_path_buf(),
            log,
            pvd,
            next_snapshot,
            bodies,
            walls_in_snapshots,
            format,
            meshes: Vec::new(),
            armour: None,
            body_files,
        })
    }
}

/// Where the bodies of the run being resumed settled (its `settled.json`), if it has them.
fn known_settled(a: &RunArgs) -> Option<Settled> {
    let text = std::fs::read_to_string(a.resume.as_ref()?.join("settled.json")).ok()?;
    serde_json::from_str(&text).ok()
}

/// How a settling phase ended, in words.
fn settle_line(r: &emps_solver::armour::SettleReport) -> String {
    format!(
        "armour: {} in air after {:.3} s ({} steps); the fastest point of any block at {:.2e} m/s",
        if r.settled { "settled" } else { "NOT settled (settle.max_time reached)" },
        r.time,
        r.steps,
        r.max_speed
    )
}

/// How far an armour layer's blocks have moved from where they settled (their poses at t = 0).
struct LayerMovement {
    /// The blocks (body indices) moved by more than half the nominal size.
    moved: Vec<usize>,
    /// The damage number N_od: displaced blocks per nominal size across the layer's width.
    n_od: f64,
    max_displacement: f64,
    mean_displacement: f64,
    /// Largest rotation (rad).
    max_rotation: f64,
}

fn armour_movement(sim: &Simulation, layer: &crate::case::ArmourInfo, initial: &[(glam::DVec3, glam::DQuat)]) -> LayerMovement {
    let mut m = LayerMovement { moved: Vec::new(), n_od: 0.0, max_displacement: 0.0, mean_displacement: 0.0, max_rotation: 0.0 };
    for b in layer.first..layer.first + layer.count {
        let (Some(body), Some(&(x0, q0))) = (sim.state.bodies.get(b), initial.get(b)) else { continue };
        let (d, angle) = emps_solver::armour::movement(body, x0, q0);
        if d > 0.5 * layer.nominal_size {
            m.moved.push(b);
        }
        m.max_displacement = m.max_displacement.max(d);
        m.mean_displacement += d / layer.count as f64;
        m.max_rotation = m.max_rotation.max(angle);
    }
    m.n_od = m.moved.len() as f64 * layer.nominal_size / layer.width;
    m
}

/// The state at the last output, written on a blow-up (with the instruments' state of that
/// step, so that a resume from it averages as the run did).
struct LastGood {
    step: u64,
    particles: Particles,
    removed: [u64; 4],
    bodies: Vec<RigidBody>,
    instruments: serde_json::Value,
}

impl LastGood {
    fn of(sim: &Simulation, observer: &InstrumentObserver) -> LastGood {
        LastGood {
            step: sim.state.step,
            particles: sim.state.particles.clone(),
            removed: sim.state.removed,
            bodies: sim.state.bodies.clone(),
            instruments: observer.state(),
        }
    }
}

/// The parameters that differ between a checkpoint's and a case's, as `name: CHECKPOINT against
/// CASE`.
fn differing_parameters(checkpoint: &emps_solver::Parameters, case: &emps_solver::Parameters) -> String {
    let (a, b) = (serde_json::to_value(checkpoint).unwrap_or_default(), serde_json::to_value(case).unwrap_or_default());
    let (Some(a), Some(b)) = (a.as_object(), b.as_object()) else {
        return String::new();
    };
    a.iter()
        .filter(|(k, v)| b.get(*k) != Some(v))
        .map(|(k, v)| format!("{k}: {v} against {}", b.get(k).map_or("none".to_string(), |w| w.to_string())))
        .collect::<Vec<_>>()
        .join(", ")
}

fn header(sim: &Simulation, outputs: &Outputs) -> Header {
    Header {
        step: sim.state.step,
        removed: sim.state.removed,
        particles: sim.state.particles.len(),
        params: sim.params,
        gates: sim.state.moving.clone(),
        bodies: sim.state.bodies.clone(),
        extra: outputs.state(),
        grid_drift: None,
        density_offset: false,
        packing_average: false,
    }
}

fn counts_json(c: [usize; 4]) -> serde_json::Value {
    json!({ "fluid": c[0], "wall": c[1], "dummy": c[2], "rigid": c[3], "total": c.iter().sum::<usize>() })
}

pub fn check(a: CheckArgs) -> Result<()> {
    let case = Case::load(&a.case, None)?;
    let (particles, gates, bodies, report) = case.build()?;
    let instruments = case.instruments(&particles, &report, &bodies)?;
    let c = report.counts;
    let p = &case.params;
    let n = particles.len();
    let sim = Simulation::new(case.params, particles, gates, bodies)?;
    let bytes = sim.bytes_per_particle();
    let steps = (case.end_time / p.dt).round() as u64;
    println!("{}: valid", a.case.display());
    println!("  particles: {} fluid, {} wall, {} dummy, {} rigid ({} in all)", c[0], c[1], c[2], c[3], n);
    if report.fluid_overlap_removed > 0 {
        println!("  fluid cells left out where walls, gates or obstacles are: {}", report.fluid_overlap_removed);
    }
    println!("  l0 = {} m, re = {} l0, rho0 = {} kg/m^3, nu = {} m^2/s", p.spacing, p.effective_radius, p.density, p.viscosity);
    match &report.hydrostatic {
        Some(h) => println!(
            "  initial state: hydrostatic (connected bodies of water: {}; up to {:.0} Pa; squeezed down by up to {:.2e} m)",
            h.water_bodies, h.max_pressure, h.max_shift
        ),
        None => println!("  initial state: on the lattice at zero pressure"),
    }
    if let Some(r) = &report.settle {
        println!("  {}", settle_line(r));
    }
    if p.density_diffusion > 0.0 {
        println!(
            "  density diffusion: delta {} (diffusion number {:.3}, at most 1){}",
            p.density_diffusion,
            p.diffusion_number(),
            if p.fused_diffusion { ", its step in the pressure gradient's pass" } else { "" }
        );
    } else {
        println!("  density diffusion: off (the study's summed density)");
    }
    if p.packing_correction > 0.0 {
        println!(
            "  packing correction: on, surface cut-off {} (the mean of the gradient's zeroth-order term taken out of the fluid's pressure gradient{})",
            p.packing_correction,
            if p.packing_time > 0.0 { format!(", as each particle's running average over {} s", p.packing_time) } else { String::new() }
        );
    } else {
        println!("  packing correction: off (the study's gradient)");
    }
    println!(
        "  walls: {}",
        match p.wall_slip {
            emps_solver::WallSlip::Study => "the study's (the wall lattice drags water sliding along it)",
            emps_solver::WallSlip::Free => "free-slip (fixed walls push along their normals only; gates and paddles fully)",
        }
    );
    println!(
        "  split runs (mpirun -n N, --ranks N): at most {} ranks, in slabs along {}",
        Simulation::slab_columns(p),
        ["x", "y"][Simulation::slab_axis(p)]
    );
    for (i, info) in case.paddle_info.iter().enumerate() {
        println!("  paddle {i}: {info}");
    }
    for (i, d) in case.damping.iter().enumerate() {
        println!("  damping zone {i}: from {:?} to {:?}, strength {} 1/s", d.start.to_array(), d.end.to_array(), d.strength);
    }
    println!("  u_max = {:.4} m/s, c = {:.4} m/s, dt = {:.4e} s", p.max_speed, p.sound_speed, p.dt);
    println!("  Courant numbers: acoustic c dt / l0 = {:.3}, velocity u_max dt / l0 = {:.3}", p.acoustic_courant(), p.velocity_courant());
    println!("  {} steps to t = {} s, {:.3e} particle-steps", steps, case.end_time, steps as f64 * n as f64);
    // `emps run` also keeps a copy of the particle arrays of the last output time (the state
    // written on a blow-up): positions, velocities, kinds, groups, ids, pressures, densities.
    let copy = (24 + 24 + 1 + 2 + 4 + 8 + 8) as f64;
    println!(
        "  memory: about {:.0} MB ({:.0} MB for the solver, {bytes:.0} bytes per particle, and {:.0} MB for the copy of the last good state)",
        n as f64 * (bytes + copy) / 1e6,
        n as f64 * bytes / 1e6,
        n as f64 * copy / 1e6
    );
    for b in &case.body_info {
        println!(
            "  body '{}': {} particles, voxel volume {:.4e} m^3 against CAD volume {:.4e} m^3 ({:+.1}%), mass {:.4} kg from the {}",
            b.name,
            b.particles,
            b.particle_volume,
            b.cad_volume,
            100.0 * (b.particle_volume - b.cad_volume) / b.cad_volume,
            b.mass,
            if b.mass_from == "cad" { "CAD solid" } else { "particles" }
        );
    }
    if !instruments.list.is_empty() {
        println!("  instruments: {}", instruments.list.iter().map(|i| i.name.as_str()).collect::<Vec<_>>().join(", "));
    }
    for w in p.warnings() {
        println!("  warning: {w}");
    }
    Ok(())
}

pub fn run(a: RunArgs) -> Result<()> {
    if let Some(t) = a.threads {
        if t == 0 {
            bail!("--threads must be at least 1");
        }
        rayon::ThreadPoolBuilder::new().num_threads(t).build_global()?;
    }
    #[cfg(feature = "mpi")]
    if let Some(comm) = crate::ranks::mpi_world() {
        if a.ranks.is_some() {
            bail!("--ranks runs ranks as threads of one process; under mpirun give the rank count to mpirun only");
        }
        return crate::ranks::run_mpi(comm, |c| run_rank(&a, Some(c)));
    }
    match a.ranks {
        Some(0) => bail!("--ranks must be at least 1"),
        Some(n) if n > 1 => crate::ranks::run_threads(n, |c| run_rank(&a, Some(c))),
        _ => run_rank(&a, None),
    }
}

/// The run on one rank: the whole of it on one process (`comm` None), or rank `comm.rank()` of
/// a split run. Rank 0 writes every output, from the state gathered at the steps it observes;
/// the other ranks step and take part in the exchanges.
pub fn run_rank(a: &RunArgs, comm: Option<Arc<dyn Comm>>) -> Result<()> {
    if let Some(c) = comm.as_ref().filter(|c| c.rank() > 0) {
        return worker(a, c.clone());
    }
    let case = Case::load(&a.case, a.end_time)?;
    if let Some(c) = &comm {
        Simulation::check_ranks(&case.params, c.size()).with_context(|| a.case.display().to_string())?;
    }
    let stem = a.case.file_stem().map(|s| s.to_string_lossy().to_string()).unwrap_or_else(|| "case".into());
    let dir = a.resume.clone().or(a.output.clone()).unwrap_or_else(|| PathBuf::from("out").join(&stem));
    if let Some(rdir) = &a.resume {
        if !rdir.is_dir() {
            bail!("cannot resume: {} is not a folder (give the output folder of the run to go on with)", rdir.display());
        }
        if !rdir.join("checkpoint.bin").is_file() {
            bail!("cannot resume: {} holds no checkpoint.bin (the run wrote none yet, or this is not its output folder)", rdir.display());
        }
    }
    if a.resume.is_none() {
        let entries = std::fs::read_dir(&dir).map(|d| d.count()).unwrap_or(0);
        if entries > 0 && !a.force {
            bail!(
                "{}: the output folder is not empty (an earlier run's outputs?); give --force to replace them, --resume {} to go on with that run, or another --output",
                dir.display(),
                dir.display()
            );
        }
        if entries > 0 {
            clear_outputs(&dir)?;
        }
    }
    std::fs::create_dir_all(dir.join("snapshots")).with_context(|| format!("{}: cannot create the output folder", dir.display()))?;
    if a.resume.is_none() {
        // The case as it was run, for the record (its relative file paths point from where the
        // original lies).
        write_atomic(&dir.join("case.toml"), |w| {
            use std::io::Write;
            w.write_all(case.text.as_bytes())
        })?;
    }

    // The instruments are checked against the scene as built at t = 0 (also when resuming:
    // sensors on bodies and gates are placed from there), before any step.
    let built = case.build_with(known_settled(a).as_ref())?;
    if let (Some(settled), None) = (Settled::of(&built.3, &built.2), &a.resume) {
        write_atomic(&dir.join("settled.json"), |w| {
            use std::io::Write;
            writeln!(w, "{}", serde_json::to_string(&settled).unwrap_or_default())
        })?;
    }
    let instruments = case.instruments(&built.0, &built.3, &built.2)?;
    // The poses the bodies' surfaces were made at (before a settling phase).
    let mesh_poses = built.3.drop_poses.clone();
    let settled = built.3.settle;
    match &settled {
        Some(r) if !r.settled => eprintln!("warning: {}", settle_line(r)),
        Some(r) if !a.quiet => eprintln!("{}", settle_line(r)),
        _ => {}
    }
    let mut observer_state = serde_json::Value::Null;
    let (mut sim, mut outputs, initial_counts, overlap, initial_bodies, initial_state) = if let Some(rdir) = &a.resume {
        let path = rdir.join("checkpoint.bin");
        let (h, particles, grid) = read_checkpoint(&path).with_context(|| "cannot resume".to_string())?;
        if h.params != case.params {
            bail!(
                "{}: the case's parameters differ from the checkpoint's in {} ({}); resume with the case file the run started from{}",
                a.case.display(),
                path.display(),
                differing_parameters(&h.params, &case.params),
                if h.params.packing_time != case.params.packing_time && h.params.packing_time == 0.0 {
                    " (a checkpoint written before emps had packing_time resumes with packing_time = 0 in [simulation])"
                } else {
                    ""
                }
            );
        }
        if h.gates != built.1 {
            bail!(
                "{}: the case's gates or paddles differ from the checkpoint's in {}; resume with the case file the run started from",
                a.case.display(),
                path.display()
            );
        }
        let mut sim = Simulation::resume(h.params, particles, h.gates, h.bodies, grid)?;
        sim.tank = case.spec.tank.map(|t| t.interior);
        sim.damping = case.damping.clone();
        sim.state.step = h.step;
        sim.state.removed = h.removed;
        if let Some(c) = &comm {
            sim.distribute(c.clone())?;
        }
        let every = ((case.output_interval / h.params.dt).round() as u64).max(1);
        let format = SnapshotFormat::of(&case, sim.reference.n0);
        let outputs = Outputs::restore(
            &dir,
            &h.extra,
            every,
            case.parsed.output.wall_pressure,
            format,
            (h.step, h.params.dt, !sim.state.bodies.is_empty()),
        )?;
        let initial: [usize; 4] = serde_json::from_value(h.extra["initial_counts"].clone()).unwrap_or_default();
        let overlap = h.extra["fluid_overlap_removed"].as_u64().unwrap_or(0) as usize;
        observer_state = h.extra["instruments"].clone();
        let initial_bodies: Vec<(glam::DVec3, glam::DQuat)> = serde_json::from_value(h.extra["initial_bodies"].clone()).unwrap_or_default();
        eprintln!("resuming {} at t = {:.4} s (step {})", dir.display(), sim.time(), sim.state.step);
        (sim, outputs, initial, overlap, initial_bodies, h.extra["initial_state"].clone())
    } else {
        let (particles, gates, bodies, report) = built;
        let mut sim = Simulation::new(case.params, particles, gates, bodies)?;
        sim.tank = case.spec.tank.map(|t| t.interior);
        sim.damping = case.damping.clone();
        if let Some(c) = &comm {
            sim.distribute(c.clone())?;
        }
        let (log, bodies) = Outputs::series(&dir, !sim.state.bodies.is_empty(), None)?;
        let outputs = Outputs {
            dir: dir.clone(),
            log,
            pvd: Vec::new(),
            next_snapshot: 0,
            bodies,
            walls_in_snapshots: case.parsed.output.wall_pressure,
            format: SnapshotFormat::of(&case, sim.reference.n0),
            meshes: Vec::new(),
            armour: None,
            body_files: Vec::new(),
        };
        let initial_bodies = sim.state.bodies.iter().map(|b| (b.position, b.orientation)).collect();
        let initial_state = match &report.hydrostatic {
            Some(r) => {
                json!({ "kind": "hydrostatic", "water_bodies": r.water_bodies, "max_pressure": r.max_pressure, "max_shift": r.max_shift })
            }
            None => json!({ "kind": "lattice" }),
        };
        (sim, outputs, report.counts, report.fluid_overlap_removed, initial_bodies, initial_state)
    };
    let every = ((case.output_interval / sim.params.dt).round() as u64).max(1);
    let resume = a.resume.as_ref().map(|_| (sim.state.step, every, sim.params.dt));
    outputs.armour = Outputs::armour_series(&dir, &case.armour_info, &initial_bodies, resume)?;
    if case.parsed.output.snapshots {
        outputs.meshes = case
            .body_info
            .iter()
            .zip(&initial_bodies)
            .enumerate()
            .map(|(b, (info, &pose))| {
                let (x0, q0) = mesh_poses.get(b).copied().unwrap_or(pose);
                // For display, lighter than the CAD (the built-in tetrapod has 177 636 triangles):
                // vertices clustered on cells of max(l0 / 2, diagonal / 80), finer than the
                // particles that carry the body.
                let cell = (0.5 * sim.params.spacing).max(info.mesh.bounds().diagonal() / 80.0);
                let light = info.mesh.clustered(cell);
                BodyMesh { x0, q0, vertices: light.vertices, triangles: light.triangles }
            })
            .collect();
    }
    for w in sim.params.warnings() {
        eprintln!("warning: {w}");
    }
    let dt = sim.params.dt;
    let schedule = Schedule::of(&case, dt);
    let end_step = schedule.end_step;
    let snapshots = case.parsed.output.snapshots;
    let walls_in_snapshots = case.parsed.output.wall_pressure;
    let instrument_definitions = instruments.definitions.clone();
    let mut observer = InstrumentObserver::new(&dir, instruments.list, a.resume.as_ref().map(|_| (sim.state.step, dt)))
        .context("cannot open the instruments' files")?;
    observer.restore(&observer_state);
    // A split run observes the state gathered on this rank (at the start, at the steps due for
    // output or an instrument, and at the end).
    let split = sim.is_distributed();
    let mut view = sim.gathered();
    if sim.state.step == 0 {
        let seen = view.as_ref().unwrap_or(&sim);
        observer.observe(seen)?;
        if snapshots && !walls_in_snapshots {
            write_snapshot(&dir.join("snapshots/boundary.vtu"), &seen.state.particles, Selection::Static, outputs.format, seen.time())?;
        }
        outputs.record(seen, snapshots)?;
    }
    let extra_state = |outputs: &Outputs, observer: &InstrumentObserver| {
        let mut v = outputs.state();
        v["instruments"] = observer.state();
        v["initial_counts"] = json!(initial_counts);
        v["fluid_overlap_removed"] = json!(overlap);
        v["initial_bodies"] = json!(initial_bodies);
        v["initial_state"] = initial_state.clone();
        v
    };
    let first = sim.state.step;
    let started = Instant::now();
    let mut progress = Progress::new(a.quiet, end_step, first);
    let mut last_good = LastGood::of(view.as_ref().unwrap_or(&sim), &observer);
    let mut failure = None;
    let instrument_list = observer.instruments();
    while sim.state.step < end_step {
        if let Err(e) = sim.advance() {
            failure = Some(e);
            break;
        }
        progress.update(a.quiet, &sim, end_step, first);
        if split {
            if schedule.output(sim.state.step) {
                view = sim.gathered();
            } else if observer.due(sim.state.step) {
                // Only the particles the instruments read at this step.
                let boxes = emps_io::instruments::support(&instrument_list, sim.state.step, &sim);
                view = sim.gathered_within(boxes.as_deref());
            } else {
                continue;
            }
        }
        let seen = view.as_ref().unwrap_or(&sim);
        observer.observe(seen)?;
        if schedule.record(sim.state.step) {
            observer.flush()?;
            outputs.record(seen, snapshots)?;
            last_good = LastGood::of(seen, &observer);
        }
        if schedule.checkpoint(sim.state.step) {
            let mut h = header(seen, &outputs);
            h.extra = extra_state(&outputs, &observer);
            observer.flush()?;
            write_checkpoint(&dir.join("checkpoint.bin"), &h, &seen.state.particles, Some(&seen.grid_state()))?;
        }
    }
    progress.finish();
    observer.flush()?;
    let wall = started.elapsed().as_secs_f64();
    let comm_stats = sim.comm_stats();
    let bytes_per_particle = sim.bytes_per_particle();
    if split {
        view = sim.gathered();
    }
    let sim = view.as_ref().unwrap_or(&sim);
    let steps_done = sim.state.step - first;
    let n = sim.state.particles.len();
    let d = sim.diagnostics();
    let timers: serde_json::Map<String, serde_json::Value> =
        sim.timers.stages().iter().map(|(k, v)| (k.to_string(), json!(v.as_secs_f64()))).collect();
    let mut summary = json!({
        "case": a.case.display().to_string(),
        "status": if failure.is_some() { "blow-up" } else { "finished" },
        "particles_initial": counts_json(initial_counts),
        "particles_final": counts_json(sim.state.particles.counts()),
        "particles_out": { "fluid": sim.state.removed[0], "wall": sim.state.removed[1], "dummy": sim.state.removed[2], "rigid": sim.state.removed[3] },
        "fluid_overlap_removed": overlap,
        "initial_state": initial_state,
        "paddles": case.paddle_info,
        "damping": case.damping,
        "steps": sim.state.step,
        "steps_this_run": steps_done,
        "simulated_time": sim.time(),
        "wall_seconds": wall,
        "particle_steps_per_second": n as f64 * steps_done as f64 / wall.max(1e-9),
        "threads": rayon::current_num_threads(),
        "dt": dt,
        "sound_speed": sim.params.sound_speed,
        "max_speed_assumed": sim.params.max_speed,
        "acoustic_courant": sim.params.acoustic_courant(),
        "velocity_courant": sim.params.velocity_courant(),
        "bytes_per_particle": bytes_per_particle,
        "reference": { "n0": sim.reference.n0, "n0_grad": sim.reference.n0_grad, "lambda0_m2": sim.reference.lambda0, "lattice_neighbours": sim.reference.neighbours },
        "stage_seconds": timers,
        "final": d,
        "wall_pressure_unreached": sim.unreached,
        "instruments": instrument_definitions.iter().map(|d| {
            let mut d = d.clone();
            d["file"] = json!(format!("instruments/{}.csv", d["name"].as_str().unwrap_or("")));
            d
        }).collect::<Vec<_>>(),
        "bodies": sim.state.bodies.iter().enumerate().map(|(b, body)| {
            let (x0, q0) = initial_bodies.get(b).copied().unwrap_or((body.position, body.orientation));
            let info = case.body_info.get(b);
            let turn = (body.orientation * q0.inverse()).normalize();
            json!({
                "name": body.name,
                "mass": body.mass,
                "particles": info.map(|i| i.particles),
                "particle_volume": info.map(|i| i.particle_volume),
                "cad_volume": info.map(|i| i.cad_volume),
                "mass_from": info.map(|i| i.mass_from.clone()),
                "initial_position": x0.to_array(),
                "final_position": body.position.to_array(),
                "displacement": (body.position - x0).to_array(),
                "rotation_degrees": 2.0 * turn.w.abs().min(1.0).acos().to_degrees(),
                "final_orientation": [body.orientation.w, body.orientation.x, body.orientation.y, body.orientation.z],
            })
        }).collect::<Vec<_>>(),
    });
    // The stages' work scales with the fluid particles: the figure to compare between cases
    // (counted in the same particle set as `n`).
    summary["fluid_particle_steps_per_second"] = json!(sim.state.particles.counts()[0] as f64 * steps_done as f64 / wall.max(1e-9));
    // Grid rebuilds this run: at a step's start, and within steps (after a move).
    summary["grid_rebuilds"] = json!({ "at_step_start": sim.sorts, "within_steps": sim.extra_sorts });
    if !case.armour_info.is_empty() {
        summary["settle"] = json!(settled);
        summary["armour"] = json!(case
            .armour_info
            .iter()
            .map(|layer| {
                let m = armour_movement(sim, layer, &initial_bodies);
                json!({
                    "layer": layer,
                    "moved": m.moved.len(),
                    "moved_blocks": m.moved.iter().map(|&b| sim.state.bodies[b].name.clone()).collect::<Vec<_>>(),
                    "n_od": m.n_od,
                    "max_displacement": m.max_displacement,
                    "mean_displacement": m.mean_displacement,
                    "max_rotation_degrees": m.max_rotation.to_degrees(),
                })
            })
            .collect::<Vec<_>>());
    }
    summary["ranks"] = json!(comm_stats.ranks);
    if split {
        summary["rank0_exchange"] = json!(comm_stats);
    }
    if let Some(e) = &failure {
        summary["error"] = json!(e.to_string());
        {
            let LastGood { step, particles, removed, bodies, instruments } = &last_good;
            write_snapshot(&dir.join("snapshots/last_good.vtu"), particles, Selection::All, outputs.format, *step as f64 * sim.params.dt)?;
            let mut h = header(sim, &outputs);
            h.step = *step;
            h.removed = *removed;
            h.particles = particles.len();
            h.bodies = bodies.clone();
            h.extra = extra_state(&outputs, &observer);
            h.extra["instruments"] = instruments.clone();
            write_checkpoint(&dir.join("checkpoint_last_good.bin"), &h, particles, None)?;
            summary["last_good_step"] = json!(step);
        }
    }
    write_atomic(&dir.join("summary.json"), |w| {
        use std::io::Write;
        writeln!(w, "{}", serde_json::to_string_pretty(&summary).unwrap_or_default())
    })?;
    if let Some(c) = &comm {
        // Every rank waits until rank 0 has written everything.
        c.all_gather(Vec::new());
    }
    if let Some(e) = failure {
        return Err(BlowUp(format!("{e}; the last good state is in {}", dir.join("snapshots/last_good.vtu").display())).into());
    }
    if !a.quiet {
        eprintln!(
            "{}: t = {:.4} s in {} steps ({wall:.1} s, {:.2} million particle-steps/s); {} particles out; results in {}",
            a.case.display(),
            sim.time(),
            sim.state.step,
            summary["particle_steps_per_second"].as_f64().unwrap_or(0.0) / 1e6,
            d.particles_out,
            dir.display()
        );
    }
    Ok(())
}

/// The steps a run writes at.
#[derive(Clone, Copy)]
struct Schedule {
    every: u64,
    checkpoint_every: u64,
    end_step: u64,
}

impl Schedule {
    /// The case's end, output and checkpoint intervals in steps of `dt`.
    fn of(case: &Case, dt: f64) -> Schedule {
        let end_step = (case.end_time / dt).round() as u64;
        let every = ((case.output_interval / dt).round() as u64).max(1);
        let checkpoint_every =
            if case.checkpoint_interval > 0.0 { ((case.checkpoint_interval / dt).round() as u64).max(1) } else { u64::MAX };
        Schedule { every, checkpoint_every, end_step }
    }

    fn record(&self, step: u64) -> bool {
        step.is_multiple_of(self.every) || step == self.end_step
    }

    fn checkpoint(&self, step: u64) -> bool {
        step.is_multiple_of(self.checkpoint_every) || step == self.end_step
    }

    fn output(&self, step: u64) -> bool {
        self.record(step) || self.checkpoint(step)
    }
}

/// A rank other than 0: builds (or resumes) the case as rank 0 does, keeps its slab, steps, and
/// takes part in the gathers at the steps rank 0 observes.
fn worker(a: &RunArgs, comm: Arc<dyn Comm>) -> Result<()> {
    let case = Case::load(&a.case, a.end_time)?;
    Simulation::check_ranks(&case.params, comm.size()).with_context(|| a.case.display().to_string())?;
    let built = case.build_with(known_settled(a).as_ref())?;
    let instruments = case.instruments(&built.0, &built.3, &built.2)?.list;
    let mut sim = if let Some(rdir) = &a.resume {
        let (h, particles, grid) = read_checkpoint(&rdir.join("checkpoint.bin")).with_context(|| "cannot resume".to_string())?;
        let mut sim = Simulation::resume(h.params, particles, h.gates, h.bodies, grid)?;
        sim.state.step = h.step;
        sim.state.removed = h.removed;
        sim
    } else {
        let (particles, gates, bodies, _) = built;
        Simulation::new(case.params, particles, gates, bodies)?
    };
    sim.tank = case.spec.tank.map(|t| t.interior);
    sim.damping = case.damping.clone();
    sim.distribute(comm.clone())?;
    let dt = sim.params.dt;
    let schedule = Schedule::of(&case, dt);
    let end_step = schedule.end_step;
    sim.gathered();
    let mut failed = false;
    while sim.state.step < end_step {
        if sim.advance().is_err() {
            failed = true;
            break;
        }
        if schedule.output(sim.state.step) {
            sim.gathered();
        } else if emps_io::instruments::due(&instruments, sim.state.step) {
            let boxes = emps_io::instruments::support(&instruments, sim.state.step, &sim);
            sim.gathered_within(boxes.as_deref());
        }
    }
    sim.gathered();
    comm.all_gather(Vec::new());
    if failed {
        return Err(Stopped(crate::EXIT_BLOW_UP).into());
    }
    Ok(())
}
