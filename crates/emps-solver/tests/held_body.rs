//! Opt-in measurement (issue 8): the fluid force on a sphere of 280 particles (r = 4 l0, density
//! 2300) held still in 0.2 m of still water, its lowest particle `GAP` cells above the floor, as a
//! fraction of rho0 g V over 0.25 s windows and over 0.5-2 s. Holding the body (its pose and its
//! particles put back after every step) takes the body's own motion and contacts out of the
//! figure. `GRADIENT=consistent` uses [`GradientForm::Consistent`]. Measures, asserts nothing:
//!
//! `GAP=3 cargo test --release -p emps-solver --test held_body -- --ignored --nocapture`
//!
//! Results are in docs/validation.md.

use emps_solver::*;
use glam::DVec3;

fn sphere_cells(r: f64, gap: i64) -> Vec<[i64; 3]> {
    let n = r.ceil() as i64 + 1;
    let mut out = Vec::new();
    for k in -n..=n {
        for j in -n..=n {
            for i in -n..=n {
                let (x, y, z) = (i as f64 + 0.5, j as f64 + 0.5, k as f64 + 0.5);
                if x * x + y * y + z * z <= r * r {
                    out.push([10 + i, 10 + j, k]);
                }
            }
        }
    }
    let lowest = out.iter().map(|c| c[2]).min().unwrap();
    out.into_iter().map(|c| [c[0], c[1], c[2] - lowest + gap]).collect()
}

#[test]
#[ignore]
fn a_held_sphere_in_still_water() {
    let gap: i64 = std::env::var("GAP").ok().and_then(|g| g.parse().ok()).unwrap_or(3);
    let gradient = match std::env::var("GRADIENT").as_deref() {
        Ok("consistent") => GradientForm::Consistent,
        Ok("study") => GradientForm::Study,
        _ => GradientForm::Corrected,
    };
    let (l0, depth) = (0.01, 0.2);
    let interior = Box3 { min: DVec3::ZERO, max: DVec3::new(0.2, 0.2, 0.3) };
    let cells = sphere_cells(4.0, gap);
    let n = cells.len();
    let body = BodySpec {
        name: "sphere".into(),
        cells,
        density: 2300.0,
        mass_properties: None,
        friction: 0.6,
        velocity: DVec3::ZERO,
        angular_velocity: DVec3::ZERO,
    };
    let spec = SceneSpec {
        spacing: l0,
        origin: DVec3::ZERO,
        tank: Some(TankSpec { interior, wall_layers: 2, dummy_layers: 2, periodic_y: false }),
        fluids: vec![Box3 { min: interior.min, max: DVec3::new(interior.max.x, interior.max.y, depth) }],
        gates: vec![],
        solids: vec![],
        bodies: vec![body],
    };
    let (particles, gates, bodies, _) = build_scene(&spec).unwrap();
    let margin = DVec3::splat(6.0 * l0);
    let mut params =
        Parameters::new(l0, (2.0 * 9.81 * depth).sqrt(), interior.min - margin, interior.max + margin + DVec3::new(0.0, 0.0, 0.2));
    params.gradient = gradient;
    let mut sim = Simulation::new(params, particles, gates, bodies).unwrap();
    sim.tank = Some(interior);
    let held = sim.state.bodies[0].clone();
    let dt = sim.params.dt;
    let buoyancy = 1000.0 * 9.81 * n as f64 * l0.powi(3);
    let mut windows = [(0.0, 0usize); 8];
    for s in 0..(2.0 / dt) as usize {
        sim.advance().unwrap();
        let w = (s as f64 * dt / 0.25) as usize;
        if w < 8 {
            windows[w].0 += sim.state.bodies[0].fluid_force.z;
            windows[w].1 += 1;
        }
        let b = &mut sim.state.bodies[0];
        (b.position, b.orientation, b.velocity, b.angular_velocity) = (held.position, held.orientation, DVec3::ZERO, DVec3::ZERO);
        let p = &mut sim.state.particles;
        for i in 0..p.len() {
            if p.kind[i] == Kind::Rigid {
                (p.pos[i], p.vel[i]) = held.particle_state((p.id[i] - held.first_id) as usize);
            }
        }
    }
    let late = windows[2..].iter().map(|w| w.0).sum::<f64>() / windows[2..].iter().map(|w| w.1).sum::<usize>() as f64 / buoyancy;
    let each: Vec<String> = windows.iter().map(|w| format!("{:.4}", w.0 / w.1 as f64 / buoyancy)).collect();
    eprintln!("{gradient:?}, gap {gap} cells, {n} particles: 0.25 s windows {}; 0.5-2 s {late:.4} of rho0 g V", each.join(" "));
}
