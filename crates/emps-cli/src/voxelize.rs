//! `emps voxelize FILE --spacing L`: STL to particles.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Context, Result};
use clap::{Args, ValueEnum};
use emps_geometry::{
    mesh_mass_properties, parse_stl, particle_mass_properties_of, repair, voxelize, DVec3, InsideMethod, Mesh, MeshReport, Placement,
    RepairOptions, Stl, VoxelizeOptions,
};
use glam::{DMat3, DQuat};
use rayon::prelude::*;
use serde_json::json;

#[derive(Clone, Copy, ValueEnum)]
pub enum Unit {
    Mm,
    Cm,
    M,
    In,
}

impl Unit {
    fn metres(self) -> f64 {
        match self {
            Unit::Mm => 1e-3,
            Unit::Cm => 1e-2,
            Unit::M => 1.0,
            Unit::In => 0.0254,
        }
    }
}

#[derive(Clone, Copy, ValueEnum)]
pub enum MethodArg {
    Auto,
    Winding,
    Scanline,
    Parity,
}

#[derive(Clone, Copy, ValueEnum)]
pub enum PlacementArg {
    Centre,
    Node,
}

#[derive(Args)]
pub struct VoxelizeArgs {
    /// STL file (binary or ASCII).
    pub file: PathBuf,
    /// Lattice spacing l0 in metres (after --unit and --scale).
    #[arg(long, value_parser = crate::parse_positive, allow_hyphen_values = true)]
    pub spacing: f64,
    /// Unit of the file's coordinates; they are converted to metres.
    #[arg(long, value_enum, default_value = "m")]
    pub unit: Unit,
    /// Extra scale factor, applied after the unit.
    #[arg(long, default_value_t = 1.0, value_parser = crate::parse_positive)]
    pub scale: f64,
    /// Rotation in degrees about x, then y, then z (fixed axes, about the file origin).
    #[arg(long, value_parser = crate::parse_triple, value_name = "X,Y,Z", allow_hyphen_values = true)]
    pub rotate: Option<[f64; 3]>,
    /// Translation in metres, applied last.
    #[arg(long, value_parser = crate::parse_triple, value_name = "X,Y,Z", allow_hyphen_values = true)]
    pub translate: Option<[f64; 3]>,
    /// A node of the global lattice (metres); default: the model's bounding-box minimum.
    #[arg(long, value_parser = crate::parse_triple, value_name = "X,Y,Z", allow_hyphen_values = true)]
    pub origin: Option<[f64; 3]>,
    /// Test and place particles at cell centres or at cell nodes.
    #[arg(long, value_enum, default_value = "centre")]
    pub placement: PlacementArg,
    /// Inside test: auto (scanline if watertight, else winding), winding, scanline, parity.
    #[arg(long, value_enum, default_value = "auto")]
    pub method: MethodArg,
    /// Weld tolerance, relative to the bounding-box diagonal.
    #[arg(long, default_value_t = 1e-6)]
    pub weld_tolerance: f64,
    /// Write the particles: .vtu (ParaView), .csv (x,y,z) or .ply.
    #[arg(long, short)]
    pub output: Option<PathBuf>,
    /// Print a machine-readable JSON summary on stdout.
    #[arg(long)]
    pub json: bool,
}

/// Reads an STL file with errors that name it.
pub fn read_stl_file(path: &Path) -> Result<Stl> {
    let meta = std::fs::metadata(path).with_context(|| format!("{}: cannot open", path.display()))?;
    if meta.is_dir() {
        bail!("{}: is a directory (expected an STL file)", path.display());
    }
    let bytes = std::fs::read(path).with_context(|| format!("{}: cannot read", path.display()))?;
    parse_stl(&bytes).with_context(|| format!("{}: not a usable STL file", path.display()))
}

/// Rotation matrix for degrees about x, then y, then z.
fn rotation(deg: [f64; 3]) -> DMat3 {
    let [x, y, z] = deg.map(f64::to_radians);
    DMat3::from_quat(DQuat::from_rotation_z(z) * DQuat::from_rotation_y(y) * DQuat::from_rotation_x(x))
}

/// A solid for a scene: an STL file or a built-in shape, converted to metres and placed.
pub fn prepare_mesh(
    path: Option<&Path>,
    shape: Option<&str>,
    unit: Option<&str>,
    scale: f64,
    rotate: [f64; 3],
    translate: [f64; 3],
) -> Result<(Mesh, MeshReport)> {
    let factor = match unit {
        None => 1.0,
        Some(u) => match Unit::from_str(u, false) {
            Ok(u) => u.metres(),
            Err(_) => bail!("unit '{u}' is not one of mm, cm, m, in"),
        },
    };
    if !(scale.is_finite() && scale > 0.0) {
        bail!("scale must be a positive number, got {scale}");
    }
    let triangles = match (path, shape) {
        (Some(p), None) => read_stl_file(p)?.triangles,
        (None, Some("tetrapod")) => emps_geometry::tetrapod_mesh(&Default::default())?.triangle_soup(),
        (None, Some(other)) => bail!("unknown shape '{other}' (expected \"tetrapod\")"),
        _ => bail!("give either file or shape"),
    };
    let r = rotation(rotate);
    let tr = DVec3::from_array(translate);
    let soup: Vec<_> = triangles.par_iter().map(|t| t.map(|p| r * (p * factor * scale) + tr)).collect();
    Ok(repair(&soup, RepairOptions::default()))
}

/// The lattice cells (cells from `origin`, centre placement) inside a mesh.
pub fn cells_on_lattice(mesh: &Mesh, watertight: bool, spacing: f64, origin: DVec3) -> Result<Vec<[i64; 3]>> {
    let options = VoxelizeOptions { spacing, origin: Some(origin), max_cells: 500_000_000, ..Default::default() };
    Ok(voxelize(mesh, watertight, &options)?.indices)
}

/// Voxelises an STL file onto a scene's lattice (cells from `origin`, centre placement) and
/// returns the lattice cells inside.
pub fn voxelize_for_scene(
    path: &Path,
    unit: Option<&str>,
    scale: f64,
    rotate: [f64; 3],
    translate: [f64; 3],
    spacing: f64,
    origin: DVec3,
) -> Result<Vec<[i64; 3]>> {
    let (mesh, report) = prepare_mesh(Some(path), None, unit, scale, rotate, translate)?;
    cells_on_lattice(&mesh, report.watertight, spacing, origin).with_context(|| format!("{}: cannot voxelise", path.display()))
}

pub fn run(a: VoxelizeArgs) -> Result<()> {
    let file = a.file.display().to_string();
    if !(a.weld_tolerance.is_finite() && a.weld_tolerance >= 0.0) {
        bail!("--weld-tolerance must be zero or a positive number, got {}", a.weld_tolerance);
    }
    let t0 = Instant::now();
    let mut stl = read_stl_file(&a.file)?;
    let t_read = t0.elapsed().as_secs_f64();

    let s = a.unit.metres() * a.scale;
    let r = rotation(a.rotate.unwrap_or([0.0; 3]));
    let tr = DVec3::from_array(a.translate.unwrap_or([0.0; 3]));
    // Placed in the file's own buffer, in parallel. Without a rotation, scale or translation (a
    // translation of +0 exactly: -0 would keep a corner's -0), the transform gives a finite corner
    // p as p + 0: each product of the identity's zeros is a zero, adding zeros leaves a non-zero
    // coordinate as it is, and the translation's +0 turns a zero of either sign into +0.
    let identity = r == DMat3::IDENTITY && s == 1.0 && tr.to_array().iter().all(|c| c.to_bits() == 0);
    let mut soup = std::mem::take(&mut stl.triangles);
    soup.par_iter_mut().flatten().for_each(|p| *p = if identity && p.is_finite() { *p + DVec3::ZERO } else { r * (*p * s) + tr });

    let t1 = Instant::now();
    let (mesh, report) = repair(&soup, RepairOptions { weld_tolerance: a.weld_tolerance });
    let t_repair = t1.elapsed().as_secs_f64();
    if mesh.triangles.is_empty() {
        bail!("{file}: no triangle is left after welding (all {} are degenerate)", report.input_triangles);
    }

    let max_cells = crate::available_memory().map(|m| m / 128).unwrap_or(2_000_000_000);
    let options = VoxelizeOptions {
        spacing: a.spacing,
        origin: a.origin.map(DVec3::from_array),
        placement: match a.placement {
            PlacementArg::Centre => Placement::Centre,
            PlacementArg::Node => Placement::Node,
        },
        method: match a.method {
            MethodArg::Auto => InsideMethod::Auto,
            MethodArg::Winding => InsideMethod::Winding,
            MethodArg::Scanline => InsideMethod::Scanline,
            MethodArg::Parity => InsideMethod::Parity,
        },
        max_cells,
        ..Default::default()
    };
    let t2 = Instant::now();
    let voxels = voxelize(&mesh, report.watertight, &options).with_context(|| format!("{file}: cannot voxelise"))?;
    let t_inside = t2.elapsed().as_secs_f64();
    if let Some(out) = &a.output {
        let points: Vec<[f64; 3]> = voxels.indices.iter().map(|&i| voxels.lattice.point(i).to_array()).collect();
        emps_io::write_points(out, &emps_io::PointCloud { points: &points, fields: &[] })?;
    }

    // Both sums in their own order, side by side. The particles' from the lattice indices as
    // they come (millions of positions need not be gathered first).
    let (mesh_props, particle_props) = rayon::join(
        || mesh_mass_properties(&mesh),
        || particle_mass_properties_of(voxels.indices.iter().map(|&i| voxels.lattice.point(i)), a.spacing),
    );
    let volume_error = if mesh_props.volume != 0.0 { (voxels.particle_volume() - mesh_props.volume) / mesh_props.volume } else { f64::NAN };
    let bounds = mesh.bounds();
    let summary = json!({
        "file": file,
        "format": stl.format,
        "solids": stl.solid_names.len(),
        "triangles": report.input_triangles,
        "triangles_kept": report.triangles,
        "vertices": report.vertices,
        "bodies": report.bodies,
        "open_edges": report.open_edges,
        "non_manifold_edges": report.non_manifold_edges,
        "degenerate_triangles": report.degenerate_triangles,
        "zero_area_triangles": report.zero_area_triangles,
        "duplicate_triangles": report.duplicate_triangles,
        "flipped_triangles": report.flipped_triangles,
        "flipped_bodies": report.flipped_bodies,
        "cavities": report.cavities,
        "non_orientable_bodies": report.non_orientable_bodies,
        "watertight": report.watertight,
        "weld_distance": report.weld_distance,
        "spacing": a.spacing,
        "placement": voxels.lattice.placement,
        "origin": voxels.lattice.origin.to_array(),
        "method": voxels.method,
        "grid_min": voxels.grid_min,
        "grid_dims": voxels.grid_dims,
        "cells_tested": voxels.grid_dims.iter().product::<usize>(),
        "particles": voxels.indices.len(),
        "mesh_volume": mesh_props.volume,
        "particle_volume": voxels.particle_volume(),
        "volume_error": volume_error,
        "bounds": { "min": bounds.min.to_array(), "max": bounds.max.to_array() },
        "mesh": { "volume": mesh_props.volume, "centre_of_mass": mesh_props.centre_of_mass.to_array(), "inertia": mesh_props.inertia },
        "particle_set": { "volume": particle_props.volume, "centre_of_mass": particle_props.centre_of_mass.to_array(), "inertia": particle_props.inertia },
        "seconds": { "read": t_read, "repair": t_repair, "inside": t_inside },
        "threads": rayon::current_num_threads(),
        "output": a.output.as_ref().map(|p| p.display().to_string()),
        "warnings": stl.warnings,
    });
    if a.json {
        println!("{}", serde_json::to_string_pretty(&summary)?);
    } else {
        print_human(&file, &stl, &report, &mesh, &summary);
    }
    Ok(())
}

fn print_human(file: &str, stl: &Stl, r: &MeshReport, mesh: &Mesh, s: &serde_json::Value) {
    let b = mesh.bounds();
    println!("{file}: {:?} STL, {} solid(s), {} triangles", stl.format, stl.solid_names.len(), r.input_triangles);
    for w in &stl.warnings {
        println!("  warning: {w}");
    }
    println!(
        "  mesh: {} vertices after welding at {:.3e} m, {} bodies, {} open edges, {} non-manifold edges, watertight: {}",
        r.vertices, r.weld_distance, r.bodies, r.open_edges, r.non_manifold_edges, r.watertight
    );
    println!(
        "  repairs: {} degenerate and {} duplicate triangles removed, {} triangles and {} bodies flipped, {} cavities",
        r.degenerate_triangles, r.duplicate_triangles, r.flipped_triangles, r.flipped_bodies, r.cavities
    );
    println!("  bounds: [{:.6}, {:.6}, {:.6}] to [{:.6}, {:.6}, {:.6}] m", b.min.x, b.min.y, b.min.z, b.max.x, b.max.y, b.max.z);
    println!(
        "  lattice: spacing {} m, {} placement, method {}, grid {} = {} cells",
        s["spacing"],
        s["placement"].as_str().unwrap_or(""),
        s["method"].as_str().unwrap_or(""),
        s["grid_dims"].as_array().map(|d| d.iter().map(|v| v.to_string()).collect::<Vec<_>>().join(" x ")).unwrap_or_default(),
        s["cells_tested"]
    );
    println!(
        "  particles: {}, particle volume {:.6e} m^3 against mesh volume {:.6e} m^3 ({:+.2}%)",
        s["particles"],
        s["particle_volume"].as_f64().unwrap_or(f64::NAN),
        s["mesh_volume"].as_f64().unwrap_or(f64::NAN),
        100.0 * s["volume_error"].as_f64().unwrap_or(f64::NAN)
    );
    let cm = |k: &str| {
        s[k]["centre_of_mass"]
            .as_array()
            .map(|a| a.iter().map(|v| format!("{:.5}", v.as_f64().unwrap_or(0.0))).collect::<Vec<_>>().join(", "))
    };
    println!("  centre of mass: mesh [{}], particles [{}] m", cm("mesh").unwrap_or_default(), cm("particle_set").unwrap_or_default());
    println!("  time: inside test {:.3} s on {} threads", s["seconds"]["inside"].as_f64().unwrap_or(0.0), s["threads"]);
    if let Some(o) = s["output"].as_str() {
        println!("  wrote {o}");
    }
}
