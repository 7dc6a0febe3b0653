//! Analytic shapes as triangle soups (boxes, spheres, tori), used to build scenes and as exact
//! references in tests.

use std::f64::consts::PI;

use glam::DVec3;

use crate::stl::Triangle;

/// An outward box with one corner at the origin and the opposite corner at `size`.
pub fn box_soup(size: DVec3) -> Vec<Triangle> {
    let p = |i: u32| size * DVec3::new((i & 1) as f64, ((i >> 1) & 1) as f64, ((i >> 2) & 1) as f64);
    let quads = [[0, 2, 3, 1], [4, 5, 7, 6], [0, 1, 5, 4], [2, 6, 7, 3], [0, 4, 6, 2], [1, 3, 7, 5]];
    quads.iter().flat_map(|q| [[p(q[0]), p(q[1]), p(q[2])], [p(q[0]), p(q[2]), p(q[3])]]).collect()
}

/// An outward UV sphere of `radius` about `centre` with `n` segments around and `n / 2` from pole
/// to pole (its volume is a little below the true sphere's; use the mesh volume as the reference).
pub fn uv_sphere(centre: DVec3, radius: f64, n: usize) -> Vec<Triangle> {
    let n = n.max(4);
    let rings = n / 2;
    let p = |i: usize, r: usize| {
        let theta = PI * r as f64 / rings as f64;
        let phi = 2.0 * PI * (i % n) as f64 / n as f64;
        centre + radius * DVec3::new(theta.sin() * phi.cos(), theta.sin() * phi.sin(), theta.cos())
    };
    let mut out = Vec::new();
    for r in 0..rings {
        for i in 0..n {
            let (a, b, c, d) = (p(i, r), p(i + 1, r), p(i + 1, r + 1), p(i, r + 1));
            if r > 0 {
                out.push([a, d, b]);
            }
            if r + 1 < rings {
                out.push([b, d, c]);
            }
        }
    }
    out
}

/// An outward torus about the z axis: tube centre radius `major`, tube radius `minor`.
pub fn torus(centre: DVec3, major: f64, minor: f64, n_major: usize, n_minor: usize) -> Vec<Triangle> {
    let p = |i: usize, k: usize| {
        let u = 2.0 * PI * (i % n_major) as f64 / n_major as f64;
        let v = 2.0 * PI * (k % n_minor) as f64 / n_minor as f64;
        let rho = major + minor * v.cos();
        centre + DVec3::new(rho * u.cos(), rho * u.sin(), minor * v.sin())
    };
    let mut out = Vec::new();
    for i in 0..n_major {
        for k in 0..n_minor {
            let (a, b, c, d) = (p(i, k), p(i + 1, k), p(i + 1, k + 1), p(i, k + 1));
            out.push([a, b, c]);
            out.push([a, c, d]);
        }
    }
    out
}

/// Reverses the corner order of every triangle (turns a shell inside out).
pub fn inverted(soup: Vec<Triangle>) -> Vec<Triangle> {
    soup.into_iter().map(|[a, b, c]| [a, c, b]).collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mass::mesh_mass_properties;
    use crate::mesh::{repair, RepairOptions};

    #[test]
    fn shapes_are_watertight_outward_and_near_their_analytic_volume() {
        let cases: Vec<(Vec<Triangle>, f64)> = vec![
            (box_soup(DVec3::new(1.0, 2.0, 3.0)), 6.0),
            (uv_sphere(DVec3::ZERO, 1.0, 128), 4.0 / 3.0 * PI),
            (torus(DVec3::ZERO, 2.0, 0.5, 128, 64), 2.0 * PI * PI * 2.0 * 0.25),
        ];
        for (soup, exact) in cases {
            let (mesh, r) = repair(&soup, RepairOptions::default());
            assert!(r.watertight && r.bodies == 1 && r.flipped_bodies == 0 && r.flipped_triangles == 0, "{r:?}");
            let v = mesh_mass_properties(&mesh).volume;
            // Inscribed polygons lose about (2 pi / n)^2 / 6 per direction.
            assert!((v - exact).abs() / exact < 5e-3, "{v} vs {exact}");
        }
    }
}
