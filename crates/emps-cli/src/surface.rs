//! `emps surface RUN`: the water's free surface of each snapshot, reconstructed from the fluid
//! particles with splashsurf_lib (marching cubes over an SPH density of the particles), written
//! as `snapshots/surface_NNNNN.vtp` with its own series `surface.pvd` for ParaView; `emps render
//! --surface` draws it.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use clap::Args;
use emps_io::vtu_read::read_vtu;
use emps_io::{write_pvd, write_vtp, VtuOptions};
use splashsurf_lib::nalgebra::Vector3;

use crate::render::{read_pvd, tank_of};

#[derive(Args)]
pub struct SurfaceArgs {
    /// Output folder of a run (with particles.pvd).
    pub run: PathBuf,
    /// Reconstruct every N-th snapshot (default: all).
    #[arg(long, default_value_t = 1)]
    pub every: usize,
    /// Kernel support radius of the density, in l0.
    #[arg(long, default_value_t = 2.5)]
    pub support: f64,
    /// Edge of the marching-cubes grid, in l0.
    #[arg(long, default_value_t = 0.5)]
    pub cube: f64,
    /// Iso-surface threshold, as a fraction of the rest density.
    #[arg(long, default_value_t = 0.6)]
    pub threshold: f64,
}

/// Vertices and triangles.
pub type Surface = (Vec<[f64; 3]>, Vec<[u32; 3]>);

/// The surface of the points `fluid` (m) for particles of spacing `l0`: vertices and triangles.
/// A particle stands for a volume l0^3 (its radius is that of the sphere of that volume).
/// One thread, so the mesh is the same on every machine.
pub fn reconstruct(fluid: &[[f64; 3]], l0: f64, support: f64, cube: f64, threshold: f64) -> Result<Surface> {
    if fluid.is_empty() {
        return Ok((Vec::new(), Vec::new()));
    }
    let radius = l0 * (3.0 / (4.0 * std::f64::consts::PI)).cbrt();
    let mut p = splashsurf_lib::Parameters::<f64>::new(radius, support * l0, cube * l0);
    p.iso_surface_threshold = threshold;
    p.enable_multi_threading = false;
    let points: Vec<Vector3<f64>> = fluid.iter().map(|x| Vector3::new(x[0], x[1], x[2])).collect();
    let r = splashsurf_lib::reconstruct_surface::<i64, f64>(&points, &p).map_err(|e| anyhow::anyhow!("surface reconstruction: {e}"))?;
    let mesh = &r.mesh;
    let vertices = mesh.vertices.iter().map(|v| [v.x, v.y, v.z]).collect();
    let triangles = mesh.triangles.iter().map(|t| [t[0] as u32, t[1] as u32, t[2] as u32]).collect();
    Ok((vertices, triangles))
}

/// The surface file of snapshot k.
pub fn surface_file(k: usize) -> String {
    format!("snapshots/surface_{k:05}.vtp")
}

pub fn run(a: SurfaceArgs) -> Result<()> {
    if a.every == 0 {
        bail!("--every must be at least 1");
    }
    for (name, v) in [("--support", a.support), ("--cube", a.cube), ("--threshold", a.threshold)] {
        if !(v.is_finite() && v > 0.0) {
            bail!("{name} must be a positive number, got {v}");
        }
    }
    if a.cube > a.support {
        bail!("--cube ({}) must be smaller than --support ({})", a.cube, a.support);
    }
    let frames = read_pvd(&a.run)?;
    let (_, _, l0, _) = tank_of(&a.run)?;
    let mut entries = Vec::new();
    for (k, f) in frames.iter().enumerate().step_by(a.every) {
        let Some((_, file)) = f.files.iter().find(|(part, _)| *part == 0) else { continue };
        let v = read_vtu(file)?;
        let kind = v.array("kind").with_context(|| format!("{}: no 'kind' array", file.display()))?;
        let fluid: Vec<[f64; 3]> = v.points.iter().zip(&kind.values).filter(|(_, k)| **k == 0.0).map(|(p, _)| *p).collect();
        let (vertices, triangles) = reconstruct(&fluid, l0, a.support, a.cube, a.threshold)?;
        let name = surface_file(k);
        write_vtp(&a.run.join(&name), &vertices, &triangles, VtuOptions::compact(f.time))?;
        entries.push((f.time, name, 0));
        eprintln!("t = {:.4} s: {} fluid particles, {} triangles", f.time, fluid.len(), triangles.len());
    }
    write_pvd(&Path::new(&a.run).join("surface.pvd"), &entries)?;
    Ok(())
}
