//! `emps shape ...`: built-in shapes written as STL.

use std::path::PathBuf;

use anyhow::{bail, Context, Result};
use clap::{Args, Subcommand};
use emps_geometry::{mesh_mass_properties, repair, tetrapod_mesh, to_ascii_stl, to_binary_stl, RepairOptions, TetrapodParameters};

#[derive(Subcommand)]
pub enum ShapeCommand {
    /// The study's tetrapod block: four tapered legs, one pointing up, in metres.
    Tetrapod(TetrapodArgs),
}

#[derive(Args)]
pub struct TetrapodArgs {
    /// Leg length, centre to tip (m).
    #[arg(long, default_value_t = 0.060, value_parser = crate::parse_positive)]
    leg_length: f64,
    /// Leg radius at the centre (m).
    #[arg(long, default_value_t = 0.020, value_parser = crate::parse_positive)]
    base_radius: f64,
    /// Leg radius at the tip (m).
    #[arg(long, default_value_t = 0.012, value_parser = crate::parse_positive)]
    tip_radius: f64,
    /// Radius of the rounded tip rim (m).
    #[arg(long, default_value_t = 0.004, value_parser = crate::parse_positive)]
    rounding: f64,
    /// Edge of the grid the surface is meshed on (m); smaller is smoother and larger files.
    #[arg(long, default_value_t = 0.001, value_parser = crate::parse_positive)]
    resolution: f64,
    /// Write ASCII STL instead of binary.
    #[arg(long)]
    ascii: bool,
    /// Output STL file.
    #[arg(long, short)]
    output: PathBuf,
}

pub fn run(cmd: ShapeCommand) -> Result<()> {
    match cmd {
        ShapeCommand::Tetrapod(a) => {
            let ext = a.output.extension().and_then(|e| e.to_str()).map(|e| e.to_ascii_lowercase());
            if ext.as_deref() != Some("stl") {
                bail!("{}: the output must be an .stl file", a.output.display());
            }
            let params = TetrapodParameters {
                leg_length: a.leg_length,
                base_radius: a.base_radius,
                tip_radius: a.tip_radius,
                rounding: a.rounding,
                resolution: a.resolution,
            };
            let raw = tetrapod_mesh(&params).context("tetrapod")?;
            // Weld and drop the slivers marching tetrahedra leaves where the surface grazes a node.
            let (mesh, report) = repair(&raw.triangle_soup(), RepairOptions::default());
            if !report.watertight {
                bail!("internal error: the generated tetrapod is not watertight ({report:?})");
            }
            let soup = mesh.triangle_soup();
            let bytes =
                if a.ascii { to_ascii_stl(&soup, "emps_tetrapod").into_bytes() } else { to_binary_stl(&soup, "emps tetrapod (metres)") };
            emps_io::write_bytes(&a.output, &bytes)?;
            let checked = mesh;
            let m = mesh_mass_properties(&checked);
            let b = checked.bounds();
            println!(
                "{}: tetrapod, {} triangles, watertight {}, volume {:.6e} m^3, bounds [{:.4}, {:.4}, {:.4}] to [{:.4}, {:.4}, {:.4}] m",
                a.output.display(),
                report.triangles,
                report.watertight,
                m.volume,
                b.min.x,
                b.min.y,
                b.min.z,
                b.max.x,
                b.max.y,
                b.max.z
            );
            Ok(())
        }
    }
}
