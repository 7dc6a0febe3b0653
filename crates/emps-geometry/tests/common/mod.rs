//! Shared helpers for the geometry tests.
#![allow(dead_code)]

use std::path::PathBuf;

use emps_geometry::*;

/// `../shared/stl` beside the checkout, or None (the caller skips with a message).
pub fn shared_stl() -> Option<PathBuf> {
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../../shared/stl");
    if dir.is_dir() {
        Some(dir)
    } else {
        eprintln!("skipping: ../shared/stl is absent");
        None
    }
}

pub fn load(path: &std::path::Path, scale: f64) -> (Mesh, MeshReport) {
    let bytes = std::fs::read(path).unwrap();
    let stl = parse_stl(&bytes).unwrap();
    let soup: Vec<Triangle> = stl.triangles.iter().map(|t| t.map(|p| p * scale)).collect();
    repair(&soup, RepairOptions::default())
}

pub fn mesh_of(soup: &[Triangle]) -> (Mesh, MeshReport) {
    repair(soup, RepairOptions::default())
}

pub fn vox(mesh: &Mesh, watertight: bool, spacing: f64, method: InsideMethod) -> Voxels {
    voxelize(mesh, watertight, &VoxelizeOptions { spacing, method, ..Default::default() }).unwrap()
}

pub fn surface_area(mesh: &Mesh) -> f64 {
    (0..mesh.triangles.len())
        .map(|t| {
            let [a, b, c] = mesh.corners(t);
            0.5 * (b - a).cross(c - a).length()
        })
        .sum()
}
