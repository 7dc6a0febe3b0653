//! Voxelised volumes against exact mesh volumes of analytic shapes, convergence with spacing,
//! and the hard cases of inside tests: cavities, overlapping shells, flipped pieces, holes.

mod common;

use std::f64::consts::PI;

use common::*;
use emps_geometry::shapes::{box_soup, inverted, torus, uv_sphere};
use emps_geometry::*;
use glam::{DMat3, DQuat};

const METHODS: [InsideMethod; 3] = [InsideMethod::Scanline, InsideMethod::Winding, InsideMethod::Parity];

fn rotated(soup: Vec<Triangle>, q: DQuat, shift: DVec3) -> Vec<Triangle> {
    let m = DMat3::from_quat(q);
    soup.into_iter().map(|t| t.map(|p| m * p + shift)).collect()
}

/// Relative volume error at each spacing; asserts it stays under the surface-layer bound and ends small.
fn check_convergence(name: &str, soup: &[Triangle], spacings: &[f64], final_tol: f64) {
    let (mesh, report) = mesh_of(soup);
    assert!(report.watertight, "{name}: {report:?}");
    let exact = mesh_mass_properties(&mesh).volume;
    let area = surface_area(&mesh);
    for method in METHODS {
        let mut errors = Vec::new();
        for &h in spacings {
            let v = vox(&mesh, true, h, method);
            let err = (v.particle_volume() - exact) / exact;
            // Only cells cut by the surface can be wrong: at most a layer of area * h.
            assert!((v.particle_volume() - exact).abs() < area * h, "{name} {method:?} h={h}: {err}");
            errors.push(err.abs());
        }
        assert!(*errors.last().unwrap() < final_tol, "{name} {method:?}: errors {errors:?}");
        assert!(errors.last().unwrap() < &errors[0].max(final_tol), "{name} {method:?}: no convergence {errors:?}");
    }
}

#[test]
fn box_sphere_torus_converge_to_their_mesh_volume() {
    let q = DQuat::from_euler(glam::EulerRot::XYZ, 0.3, -0.7, 1.1);
    let shift = DVec3::new(0.123, -0.456, 0.789);
    check_convergence("box", &rotated(box_soup(DVec3::new(1.0, 0.6, 0.4)), q, shift), &[0.1, 0.05, 0.02, 0.01], 0.005);
    check_convergence("sphere", &uv_sphere(shift, 0.5, 96), &[0.1, 0.05, 0.02, 0.01], 0.005);
    check_convergence("torus", &rotated(torus(DVec3::ZERO, 0.6, 0.2, 96, 48), q, shift), &[0.1, 0.05, 0.02, 0.01], 0.01);
    // A thin plate (three cells thick at the finest spacing), rotated off the lattice.
    check_convergence("plate", &rotated(box_soup(DVec3::new(1.0, 0.8, 0.03)), q, shift), &[0.02, 0.01, 0.005], 0.03);
}

#[test]
fn sphere_volume_approaches_the_analytic_one() {
    let (mesh, _) = mesh_of(&uv_sphere(DVec3::ZERO, 1.0, 256));
    let exact = 4.0 / 3.0 * PI;
    let v = vox(&mesh, true, 0.01, InsideMethod::Auto).particle_volume();
    assert!((v - exact).abs() / exact < 1e-3, "{v} vs {exact}");
}

#[test]
fn hollow_sphere_cavity_is_outside_however_the_inner_shell_is_oriented() {
    let outer = uv_sphere(DVec3::ZERO, 1.0, 64);
    let inner = uv_sphere(DVec3::ZERO, 0.6, 48);
    for inner in [inner.clone(), inverted(inner)] {
        let mut soup = outer.clone();
        soup.extend(inner);
        let (mesh, report) = mesh_of(&soup);
        assert_eq!((report.bodies, report.cavities), (2, 1), "{report:?}");
        let exact = mesh_mass_properties(&mesh).volume;
        assert!(exact > 0.0 && exact < 4.0 / 3.0 * PI * 0.8);
        for method in METHODS {
            let v = vox(&mesh, true, 0.04, method);
            assert!((v.particle_volume() - exact).abs() / exact < 0.02, "{method:?}: {} vs {exact}", v.particle_volume());
            // The centre of the cavity holds no particle.
            assert!(v.positions().iter().all(|p| p.length() > 0.55));
        }
    }
}

#[test]
fn overlapping_shells_unite_under_winding_and_cancel_under_parity() {
    let mut soup = box_soup(DVec3::new(2.0, 1.0, 1.0));
    soup.extend(rotated(box_soup(DVec3::new(2.0, 1.0, 1.0)), DQuat::IDENTITY, DVec3::new(1.0, 0.0, 0.0)));
    let (mesh, report) = mesh_of(&soup);
    assert_eq!((report.bodies, report.cavities), (2, 0));
    let h = 0.1;
    let count = |m| vox(&mesh, report.watertight, h, m).indices.len();
    // Union: 3 x 1 x 1; overlap 1 x 1 x 1; parity keeps the 2 x 1 x 1 that is covered once.
    assert_eq!(count(InsideMethod::Scanline), 3000);
    assert_eq!(count(InsideMethod::Winding), 3000);
    assert_eq!(count(InsideMethod::Parity), 2000);
}

#[test]
fn flipped_pieces_and_inside_out_bodies_come_out_right() {
    let reference = uv_sphere(DVec3::ZERO, 1.0, 48);
    let (mesh, _) = mesh_of(&reference);
    let expected = vox(&mesh, true, 0.05, InsideMethod::Scanline).indices;
    let mut broken = reference.clone();
    for (i, t) in broken.iter_mut().enumerate() {
        if i % 3 == 0 {
            t.swap(1, 2);
        }
    }
    for soup in [broken, inverted(reference)] {
        let (mesh, report) = mesh_of(&soup);
        assert!(report.watertight, "{report:?}");
        for method in METHODS {
            assert_eq!(vox(&mesh, true, 0.05, method).indices, expected, "{method:?}");
        }
    }
}

#[test]
fn winding_number_tolerates_holes() {
    let sphere = uv_sphere(DVec3::ZERO, 1.0, 64);
    let (full, _) = mesh_of(&sphere);
    let exact = vox(&full, true, 0.05, InsideMethod::Scanline).indices.len() as f64;
    // Punch holes: drop one triangle in forty.
    let holed: Vec<Triangle> = sphere.iter().enumerate().filter(|(i, _)| i % 40 != 7).map(|(_, t)| *t).collect();
    let (mesh, report) = mesh_of(&holed);
    assert!(!report.watertight && report.open_edges > 0);
    let auto = vox(&mesh, report.watertight, 0.05, InsideMethod::Auto);
    assert_eq!(auto.method, InsideMethod::Winding);
    let n = auto.indices.len() as f64;
    assert!((n - exact).abs() / exact < 0.005, "{n} vs {exact}");
}

#[test]
fn fast_winding_number_matches_the_brute_force_oracle() {
    let mut soup = torus(DVec3::ZERO, 0.6, 0.25, 64, 32);
    soup.retain(|t| t[0].x < 0.7); // open it: a cut torus
    let (mesh, _) = mesh_of(&soup);
    let bvh = Bvh::new(&mesh);
    let mut state = 12345u64;
    let mut rnd = || {
        state = state.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        ((state >> 11) as f64 / (1u64 << 53) as f64) * 2.0 - 1.0
    };
    let mut worst: f64 = 0.0;
    for _ in 0..3000 {
        let q = DVec3::new(rnd(), rnd(), 0.5 * rnd());
        let exact = winding_number_brute_force(&mesh, q);
        let fast = bvh.winding_number(&mesh, q, 2.0);
        worst = worst.max((fast - exact).abs());
        assert!((bvh.winding_number(&mesh, q, f64::INFINITY) - exact).abs() < 1e-9);
    }
    assert!(worst < 0.02, "largest far-field error {worst}");
}

#[test]
fn the_lattice_is_global_adjacent_parts_neither_gap_nor_overlap() {
    // Two boxes sharing a face, voxelised separately on one lattice, tile their union exactly.
    let origin = Some(DVec3::new(0.013, -0.021, 0.007));
    let a = box_soup(DVec3::new(0.5, 0.4, 0.3));
    let b = rotated(box_soup(DVec3::new(0.5, 0.4, 0.3)), DQuat::IDENTITY, DVec3::new(0.5, 0.0, 0.0));
    let whole = box_soup(DVec3::new(1.0, 0.4, 0.3));
    for placement in [Placement::Centre, Placement::Node] {
        let run = |soup: &[Triangle]| {
            let (m, r) = mesh_of(soup);
            voxelize(&m, r.watertight, &VoxelizeOptions { spacing: 0.037, origin, placement, ..Default::default() }).unwrap().indices
        };
        let (ia, ib, iw) = (run(&a), run(&b), run(&whole));
        let mut joined = ia.clone();
        joined.extend(&ib);
        joined.sort_by_key(|i| [i[2], i[1], i[0]]);
        assert_eq!(joined, iw, "{placement:?}");
        assert!(ia.iter().all(|i| !ib.contains(i)));
    }
}

#[test]
fn node_placement_is_centre_placement_shifted_by_half_a_cell() {
    let (mesh, r) = mesh_of(&torus(DVec3::ZERO, 0.6, 0.2, 48, 24));
    let h = 0.03;
    let o = DVec3::new(0.001, 0.002, 0.003);
    let node =
        voxelize(&mesh, r.watertight, &VoxelizeOptions { spacing: h, origin: Some(o), placement: Placement::Node, ..Default::default() })
            .unwrap();
    let centre =
        voxelize(&mesh, r.watertight, &VoxelizeOptions { spacing: h, origin: Some(o - DVec3::splat(h / 2.0)), ..Default::default() })
            .unwrap();
    let (pn, pc) = (node.positions(), centre.positions());
    assert_eq!(pn.len(), pc.len());
    assert!(pn.iter().zip(&pc).all(|(a, b)| (*a - *b).length() < 1e-12));
}

#[test]
fn particle_mass_properties_converge_to_the_mesh_solid() {
    let (mesh, _) = mesh_of(&uv_sphere(DVec3::new(0.1, 0.2, 0.3), 0.5, 128));
    let m = mesh_mass_properties(&mesh);
    let analytic = 0.4 * m.volume * 0.25;
    assert!((m.inertia[0][0] - analytic).abs() / analytic < 0.01);
    let v = vox(&mesh, true, 0.01, InsideMethod::Auto);
    let p = particle_mass_properties(&v.positions(), 0.01);
    assert!((p.centre_of_mass - m.centre_of_mass).length() < 1e-3);
    for k in 0..3 {
        assert!((p.inertia[k][k] - m.inertia[k][k]).abs() / m.inertia[k][k] < 0.01, "{:?} vs {:?}", p.inertia, m.inertia);
    }
}

#[test]
fn results_do_not_depend_on_the_thread_count() {
    let (mesh, r) = mesh_of(&torus(DVec3::ZERO, 0.6, 0.2, 64, 32));
    let run = |threads: usize, method| {
        rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap().install(|| vox(&mesh, r.watertight, 0.02, method).indices)
    };
    for method in METHODS {
        assert_eq!(run(1, method), run(2, method), "{method:?}");
        assert_eq!(run(1, method), run(3, method), "{method:?}");
    }
}

#[test]
fn bad_requests_are_refused_before_allocating() {
    let (mesh, r) = mesh_of(&box_soup(DVec3::ONE));
    for s in [0.0, -1.0, f64::NAN, f64::INFINITY] {
        assert!(matches!(
            voxelize(&mesh, r.watertight, &VoxelizeOptions { spacing: s, ..Default::default() }),
            Err(VoxelizeError::BadSpacing(_))
        ));
    }
    let tiny = voxelize(&mesh, r.watertight, &VoxelizeOptions { spacing: 1e-7, ..Default::default() });
    assert!(matches!(tiny, Err(VoxelizeError::TooManyCells { .. })), "{tiny:?}");
    let empty = Mesh::default();
    assert_eq!(voxelize(&empty, false, &VoxelizeOptions::default()).unwrap_err(), VoxelizeError::EmptyMesh);
}
