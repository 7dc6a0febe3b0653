//! Rigid bodies (METHOD.md section 7): free fall, free rotation, Archimedes, resting on the floor,
//! and momentum exchanged with the fluid.

mod common;

use common::Fit;
use emps_solver::*;
use glam::DVec3;

fn block(min: [i64; 3], size: [i64; 3]) -> Vec<[i64; 3]> {
    let mut out = Vec::new();
    for k in 0..size[2] {
        for j in 0..size[1] {
            for i in 0..size[0] {
                out.push([min[0] + i, min[1] + j, min[2] + k]);
            }
        }
    }
    out
}

fn body(name: &str, cells: Vec<[i64; 3]>, density: f64) -> BodySpec {
    BodySpec {
        name: name.into(),
        cells,
        density,
        mass_properties: None,
        friction: 0.6,
        velocity: DVec3::ZERO,
        angular_velocity: DVec3::ZERO,
    }
}

fn vacuum(bodies: Vec<BodySpec>, fluids: Vec<Box3>, gravity: DVec3, gradient: GradientForm) -> Simulation {
    let l0 = 0.01;
    let spec = SceneSpec { spacing: l0, origin: DVec3::ZERO, tank: None, fluids, gates: vec![], solids: vec![], bodies };
    let (particles, gates, bodies, _) = build_scene(&spec).unwrap();
    let mut params = Parameters::new(l0, 2.0, DVec3::splat(-0.3), DVec3::splat(0.3));
    params.gravity = gravity;
    params.gradient = gradient;
    Simulation::new(params, particles, gates, bodies).unwrap()
}

#[test]
fn a_body_in_vacuum_falls_as_g_t2_over_2() {
    let g = DVec3::new(0.0, 0.0, -9.81);
    let mut sim = vacuum(vec![body("cube", block([0, 0, 0], [4, 4, 4]), 2300.0)], vec![], g, GradientForm::Corrected);
    let z0 = sim.state.bodies[0].position.z;
    let dt = sim.params.dt;
    for _ in 0..300 {
        sim.advance().unwrap();
    }
    let t = sim.time();
    let z = sim.state.bodies[0].position.z;
    // Symplectic Euler: z_n = z0 - g dt^2 n (n + 1) / 2, i.e. g t^2 / 2 plus g t dt / 2.
    let exact = z0 - 0.5 * 9.81 * t * t;
    assert!((z - exact).abs() <= 0.5 * 9.81 * t * dt * 1.000001, "z {z} against {exact}");
    assert!((sim.state.bodies[0].velocity.z + 9.81 * t).abs() < 1e-9);
    // The particles moved with it, rigidly.
    let p = &sim.state.particles;
    let zs: Vec<f64> = (0..p.len()).map(|i| p.pos[i].z).collect();
    let spread = zs.iter().cloned().fold(f64::MIN, f64::max) - zs.iter().cloned().fold(f64::MAX, f64::min);
    assert!((spread - 0.03).abs() < 1e-9, "the body deformed: {spread}");
}

#[test]
fn a_spinning_body_keeps_its_angular_momentum() {
    let mut b = body("box", block([0, 0, 0], [3, 5, 7]), 1500.0);
    b.angular_velocity = DVec3::new(3.0, -2.0, 5.0);
    let mut sim = vacuum(vec![b], vec![], DVec3::ZERO, GradientForm::Corrected);
    let l0 = sim.state.bodies[0].angular_momentum();
    let e0 = 0.5 * sim.state.bodies[0].angular_velocity.dot(l0);
    for _ in 0..2000 {
        sim.advance().unwrap();
    }
    let body = &sim.state.bodies[0];
    let l = body.angular_momentum();
    let e = 0.5 * body.angular_velocity.dot(l);
    assert!((l - l0).length() / l0.length() < 1e-10, "L {l} against {l0}");
    // Not a principal axis: the body tumbles (omega changes) while L and the energy stay.
    assert!((body.angular_velocity - DVec3::new(3.0, -2.0, 5.0)).length() > 0.1);
    assert!((e - e0).abs() / e0 < 1e-3, "energy {e} against {e0}");
    // Still rigid: particle distances kept.
    let p = &sim.state.particles;
    let (a, c) = (0, p.len() - 1);
    let d0 = ((2.0f64).powi(2) + 4.0f64.powi(2) + 6.0f64.powi(2)).sqrt() * 0.01;
    let (ia, ic) = ((0..p.len()).find(|&i| p.id[i] == a as u32).unwrap(), (0..p.len()).find(|&i| p.id[i] == c as u32).unwrap());
    assert!((p.pos[ia].distance(p.pos[ic]) - d0).abs() < 1e-9);
}

#[test]
fn momentum_lost_by_the_body_is_gained_by_the_fluid() {
    // No gravity, no walls: a body thrown into a block of water.
    let mut b = body("cube", block([0, 0, 0], [4, 4, 4]), 2000.0);
    b.velocity = DVec3::new(0.8, 0.1, 0.0);
    let water = Box3 { min: DVec3::new(0.05, -0.02, -0.02), max: DVec3::new(0.13, 0.06, 0.06) };
    let mut sim = vacuum(vec![b], vec![water], DVec3::ZERO, GradientForm::Study);
    // The study's model, in which fluid and body exchange exactly opposite forces (the default
    // corrective gradient on body particles does not).
    sim.params.wall_pressure = WallPressure::Density;
    let m = sim.params.density * sim.params.spacing.powi(3);
    let momentum = |sim: &Simulation| {
        let p = &sim.state.particles;
        let fluid: DVec3 = (0..p.len()).filter(|&i| p.kind[i] == Kind::Fluid).map(|i| m * p.vel[i]).sum();
        (fluid, sim.state.bodies[0].mass * sim.state.bodies[0].velocity)
    };
    let (f0, b0) = momentum(&sim);
    for _ in 0..400 {
        sim.advance().unwrap();
    }
    let (f1, b1) = momentum(&sim);
    // The body was slowed by the water, and the water got exactly that momentum.
    assert!((b0 - b1).length() > 0.05 * b0.length(), "no interaction: {b0} -> {b1}");
    assert!(((f1 + b1) - (f0 + b0)).length() < 1e-9 * b0.length(), "momentum {} -> {}", f0 + b0, f1 + b1);
}

/// Water `depth` deep over the whole floor of a tank with 2 wall and 2 dummy layers at l0 = 1 cm,
/// with `bodies` (the water they overlap removed), the bodies touching the tank's faces as planes.
fn pool(interior: Box3, depth: f64, bodies: Vec<BodySpec>, wall_pressure: WallPressure) -> (Simulation, SceneReport) {
    pool_at(0.01, interior, depth, bodies, wall_pressure, false)
}

/// [`pool`] at spacing `l0`, the water on the lattice or in its hydrostatic state.
fn pool_at(
    l0: f64,
    interior: Box3,
    depth: f64,
    bodies: Vec<BodySpec>,
    wall_pressure: WallPressure,
    hydrostatic: bool,
) -> (Simulation, SceneReport) {
    let spec = SceneSpec {
        spacing: l0,
        origin: DVec3::ZERO,
        tank: Some(TankSpec { interior, wall_layers: 2, dummy_layers: 2, periodic_y: false }),
        fluids: vec![Box3 { min: interior.min, max: DVec3::new(interior.max.x, interior.max.y, depth) }],
        gates: vec![],
        solids: vec![],
        bodies,
    };
    let (mut particles, gates, bodies, report) = build_scene(&spec).unwrap();
    let u_max = (2.0 * 9.81 * depth).sqrt();
    let margin = DVec3::splat(6.0 * l0);
    let mut params = Parameters::new(l0, u_max, interior.min - margin, interior.max + margin + DVec3::new(0.0, 0.0, 0.2));
    params.wall_pressure = wall_pressure;
    if hydrostatic {
        initial::hydrostatic(&mut particles, spec.origin, &params).unwrap();
    }
    let mut sim = Simulation::new(params, particles, gates, bodies).unwrap();
    sim.tank = Some(interior);
    (sim, report)
}

#[test]
fn a_light_box_floats_at_half_its_height_and_a_heavy_one_rests_on_the_floor() {
    let l0 = 0.01;
    let depth = 0.15;
    let interior = Box3 { min: DVec3::ZERO, max: DVec3::new(0.3, 0.2, 0.25) };
    // Light box 6 x 6 x 4 cells, density 500, placed with its bottom 2 cm under the surface;
    // heavy box 4 x 4 x 4, density 2300, released in mid-water.
    let light = body("light", block([3, 7, 13], [6, 6, 4]), 500.0);
    let heavy = body("heavy", block([20, 8, 5], [4, 4, 4]), 2300.0);
    let (mut sim, report) = pool(interior, depth, vec![light, heavy], WallPressure::Extrapolated);
    assert_eq!(report.fluid_overlap_removed, 6 * 6 * 2 + 4 * 4 * 4);
    let steps = (1.5 / sim.params.dt).round() as u64;
    let mut drafts = Vec::new();
    for s in 0..steps {
        sim.advance().unwrap();
        if s > steps / 2 && s % 20 == 0 {
            let p = &sim.state.particles;
            // Water level away from the boxes, and the light box's bottom.
            let level = (0..p.len())
                .filter(|&i| p.kind[i] == Kind::Fluid && p.pos[i].x > 0.12 && p.pos[i].x < 0.18)
                .map(|i| p.pos[i].z)
                .fold(f64::MIN, f64::max)
                + 0.5 * l0;
            let bottom = (0..p.len()).filter(|&i| p.kind[i] == Kind::Rigid && p.group[i] == 1).map(|i| p.pos[i].z).fold(f64::MAX, f64::min)
                - 0.5 * l0;
            drafts.push(level - bottom);
        }
    }
    let draft = drafts.iter().sum::<f64>() / drafts.len() as f64;
    eprintln!("light box: mean draft {draft:.4} m (Archimedes: 0.0200 m)");
    // Archimedes: draft = rho_b / rho0 * height = 0.02 m. The water level and the box bottom are
    // each known to about half a spacing (one particle layer), hence the tolerance.
    assert!((draft - 0.02).abs() < 0.5 * l0, "draft {draft}");
    let heavy = &sim.state.bodies[1];
    let p = &sim.state.particles;

    let lowest = (0..p.len()).filter(|&i| p.kind[i] == Kind::Rigid && p.group[i] == 2).map(|i| p.pos[i].z).fold(f64::MAX, f64::min);
    eprintln!(
        "heavy box: lowest particle centre at {lowest:.5} m (touching at {:.5}), speed {:.2e} m/s, centre {:?}, orientation {:?}, fluid force {:?}, contact {:?}",
        0.5 * l0,
        heavy.velocity.length(),
        heavy.position,
        heavy.orientation,
        heavy.fluid_force,
        heavy.contact_force
    );
    // Resting: the floor's wall particles sit at -l0 / 2, contact at one spacing.
    assert!(lowest > 0.5 * l0 - 0.05 * l0 && lowest < 0.5 * l0 + 0.05 * l0, "the heavy box sits at {lowest}");
    assert!(heavy.velocity.length() < 0.01, "the heavy box still moves at {}", heavy.velocity.length());
}

/// A box on the floor under gravity tilted by theta is a block on an incline: with
/// tan(theta) below the friction coefficient it sticks (the tangential springs hold it: no
/// creep), above it slides with acceleration g (sin(theta) - mu cos(theta)).
#[test]
fn a_box_on_an_incline_sticks_below_the_friction_angle_and_slides_above_it() {
    let mu = 0.6;
    let run = |tan_theta: f64| {
        let theta = tan_theta.atan();
        let g = 9.81 * DVec3::new(theta.sin(), 0.0, -theta.cos());
        let mut sim = vacuum(vec![body("box", block([0, 0, 0], [4, 4, 2]), 2300.0)], vec![], g, GradientForm::Corrected);
        sim.tank = Some(Box3 { min: DVec3::new(-0.25, -0.25, 0.0), max: DVec3::new(0.25, 0.25, 0.5) });
        let dt = sim.params.dt;
        // Short enough that the sliding box stays clear of the far wall.
        let settle = (0.1 / dt).round() as usize;
        let span = (0.2 / dt).round() as usize;
        for _ in 0..settle {
            sim.advance().unwrap();
        }
        let (x0, v0, t0) = (sim.state.bodies[0].position.x, sim.state.bodies[0].velocity.x, sim.time());
        for _ in 0..span {
            sim.advance().unwrap();
        }
        let b = &sim.state.bodies[0];
        (b.position.x - x0, (b.velocity.x - v0) / (sim.time() - t0), b.position.z, theta)
    };
    let l0 = 0.01;
    let (moved, _, z, _) = run(0.5 * mu);
    eprintln!("tan(theta) = {}: moved {moved:.3e} m in 0.2 s, centre at z = {z:.5} m", 0.5 * mu);
    // Viscous friction alone would creep at g sin(theta) / omega, about 2 mm/s here.
    assert!(moved.abs() < 0.01 * l0, "the box crept {moved} m");
    assert!((z - l0).abs() < 0.05 * l0, "the box sank to {z}");
    let (_, accel, _, theta) = run(1.5 * mu);
    let exact = 9.81 * (theta.sin() - mu * theta.cos());
    eprintln!("tan(theta) = {}: acceleration {accel:.4} m/s^2 against {exact:.4}", 1.5 * mu);
    assert!((accel - exact).abs() < 0.02 * exact, "acceleration {accel} against {exact}");
}

/// A heavy box resting on the floor under still water (issue 8): with the extrapolated wall
/// pressure (the default) the fluid force on it is its buoyancy rho0 g V within a few per cent
/// (the water under its footprint keeps its hydrostatic pressure); with the study's wall
/// pressure it feels almost none, since the lattice under it is barely compressed.
#[test]
fn a_box_resting_on_the_floor_feels_its_buoyancy() {
    let l0: f64 = 0.01;
    let depth = 0.15;
    let interior = Box3 { min: DVec3::ZERO, max: DVec3::new(0.16, 0.16, 0.2) };
    let run = |mode: WallPressure| {
        let (mut sim, _) = pool(interior, depth, vec![body("box", block([6, 6, 0], [4, 4, 4]), 2300.0)], mode);
        // The force on a block of 64 particles swings by 10-15 % over 0.1 s windows (the water
        // rings after the lattice start), and two runs whose sums differ only in rounding drift
        // apart after 0.4 s: means over 0.4-0.8 s of 1.015 and 1.116 were measured, over 0.4-1.6 s
        // 0.920 and 1.025. Hence the long window, and the 10 % below.
        let (mode_end, from) = if mode == WallPressure::Extrapolated { (1.6, 0.4) } else { (0.8, 0.4) };
        let steps = (mode_end / sim.params.dt).round() as usize;
        let first = (from / sim.params.dt).round() as usize;
        let (mut fz, mut torque, mut n) = (0.0, DVec3::ZERO, 0);
        for s in 0..steps {
            sim.advance().unwrap();
            if s >= first {
                fz += sim.state.bodies[0].fluid_force.z;
                torque += sim.state.bodies[0].fluid_torque;
                n += 1;
            }
        }
        (fz / n as f64, torque / n as f64, sim.state.bodies[0].orientation)
    };
    let buoyancy = 1000.0 * 9.81 * 64.0 * l0.powi(3);
    let (fz, torque, q) = run(WallPressure::Extrapolated);
    eprintln!("extrapolated: fluid force {fz:.4} N against rho0 g V = {buoyancy:.4} N ({:.3}), torque {torque:?}", fz / buoyancy);
    assert!((fz / buoyancy - 1.0).abs() < 0.10, "fluid force {fz} against {buoyancy}");
    // No spurious moment (as the buoyancy shifted by less than a tenth of a spacing), and the
    // box stays flat on the floor.
    assert!(torque.length() < 0.1 * l0 * buoyancy, "torque {torque}");
    assert!(2.0 * q.w.abs().min(1.0).acos().to_degrees() < 1.0, "the box turned: {q:?}");
    let (fz, _, _) = run(WallPressure::Density);
    eprintln!("study's wall pressure: fluid force {fz:.4} N ({:.3})", fz / buoyancy);
    assert!(fz < 0.3 * buoyancy, "the study's model gave {fz}");
}

/// A body's particles carry its own mass (that of its CAD solid, which voxels only
/// approximate), so they displace the solid's volume: the box of 64 particles given the mass
/// and inertia of a solid 1.5 times its voxels' volume feels 1.5 times their buoyancy.
#[test]
fn a_body_displaces_the_volume_its_mass_gives_it() {
    let l0: f64 = 0.01;
    let interior = Box3 { min: DVec3::ZERO, max: DVec3::new(0.16, 0.16, 0.2) };
    let (mut sim, _) = pool(interior, 0.15, vec![body("box", block([6, 6, 0], [4, 4, 4]), 2300.0)], WallPressure::Extrapolated);
    let b = &mut sim.state.bodies[0];
    b.mass *= 1.5;
    for row in &mut b.inertia_body {
        for v in row {
            *v *= 1.5;
        }
    }
    let (first, steps) = ((0.4 / sim.params.dt).round() as usize, (1.6 / sim.params.dt).round() as usize);
    let (mut fz, mut n) = (0.0, 0);
    for s in 0..steps {
        sim.advance().unwrap();
        if s >= first {
            fz += sim.state.bodies[0].fluid_force.z;
            n += 1;
        }
    }
    let buoyancy = 1000.0 * 9.81 * 1.5 * 64.0 * l0.powi(3);
    let ratio = fz / n as f64 / buoyancy;
    eprintln!("fluid force over rho0 g V of the solid: {ratio:.3}");
    // The same 10 % as the resting box above (the water rings). Counting each particle as
    // rho_s l0^3, as before, read 0.735 here.
    assert!((ratio - 1.0).abs() < 0.10, "fluid force {ratio} of the solid's buoyancy");
}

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

/// The cells whose centres lie inside the built-in tetrapod (one leg up, or `turned` 90 degrees
/// about x), centred over cell (10, 10), lowest layer `gap` cells above the floor.
fn tetrapod_cells(turned: bool, gap: i64) -> Vec<[i64; 3]> {
    let t = emps_geometry::TetrapodParameters::default();
    let mut out = Vec::new();
    for k in -8..8 {
        for j in -8..8 {
            for i in -8..8 {
                let p = DVec3::new(i as f64 + 0.5, j as f64 + 0.5, k as f64 + 0.5) * 0.01;
                // Turned: the block's z axis along y.
                let q = if turned { DVec3::new(p.x, -p.z, p.y) } else { p };
                if t.implicit(q) < 0.0 {
                    out.push([10 + i, 10 + j, k]);
                }
            }
        }
    }
    let lowest = out.iter().map(|c| c[2]).min().unwrap();
    out.into_iter().map(|c| [c[0], c[1], c[2] - lowest + gap]).collect()
}

/// Opt-in measurement (issue 8): the fluid force on a body held still in 0.2 m of still water,
/// as a fraction of rho0 g V over 0.25 s windows and over 0.5 s to the end. The body is a sphere
/// of 280 particles (r = 4 l0, density 2300), or with `SHAPE=tetrapod` / `SHAPE=tetrapod_turned`
/// the built-in tetrapod (156 particles) on three tips or turned 90 degrees about x; its lowest
/// particle `GAP` cells above the floor. Holding the body (its pose and its particles put back
/// after every step) takes the body's own motion and contacts out of the figure.
/// - `GRADIENT=consistent` (or `study`) picks the gradient;
/// - `DAMPING=A` sets the artificial viscosity;
/// - `DURATION=S` runs S seconds (default 2);
/// - `GAPDIAG=1` also prints, from 1 s to the end, the mean pressures of the water under the body
///   and away from it, and least-squares pressure slopes of the body's particles and of the fluid
///   away from it at the body's heights.
///
/// Measures, asserts nothing:
/// `GAP=3 cargo test --release -p emps-solver --test rigid_body -- --ignored --nocapture`.
/// Results in docs/validation.md.
#[test]
#[ignore]
fn a_held_sphere_in_still_water() {
    let gap: i64 = std::env::var("GAP").ok().and_then(|g| g.parse().ok()).unwrap_or(3);
    let gradient = match std::env::var("GRADIENT").as_deref() {
        Ok("consistent") => GradientForm::Consistent,
        Ok("study") => GradientForm::Study,
        _ => GradientForm::Corrected,
    };
    let (l0, depth): (f64, f64) = (0.01, 0.2);
    let interior = Box3 { min: DVec3::ZERO, max: DVec3::new(0.2, 0.2, 0.3) };
    let shape = std::env::var("SHAPE").unwrap_or_else(|_| "sphere".into());
    let cells = match shape.as_str() {
        "tetrapod" => tetrapod_cells(false, gap),
        "tetrapod_turned" => tetrapod_cells(true, gap),
        _ => sphere_cells(4.0, gap),
    };
    let n = cells.len();
    let (mut sim, _) = pool(interior, depth, vec![body("sphere", cells, 2300.0)], WallPressure::Extrapolated);
    sim.params.gradient = gradient;
    if let Some(a) = std::env::var("DAMPING").ok().and_then(|a| a.parse().ok()) {
        sim.params.artificial_viscosity = a;
    }
    let held = sim.state.bodies[0].clone();
    let dt = sim.params.dt;
    let buoyancy = 1000.0 * 9.81 * n as f64 * l0.powi(3);
    let duration: f64 = std::env::var("DURATION").ok().and_then(|g| g.parse().ok()).unwrap_or(2.0);
    let count = (duration / 0.25).ceil() as usize;
    let mut windows = vec![(0.0, 0usize); count];
    let mut energy = vec![0.0; count];
    // GAPDIAG: mean pressures over 1-2 s: fluid under the body and far from it below z = 0.01,
    // the body's lowest layer and the fluid far from it at that height.
    let mut diag = [0.0f64; 8];
    // GAPDIAG: least-squares P = a + b z of the body's particles, and of the fluid away from it
    // over the body's heights.
    let mut fit = [Fit::default(), Fit::default()];
    for s in 0..(duration / dt) as usize {
        sim.advance().unwrap();
        let w = (s as f64 * dt / 0.25) as usize;
        if w < count {
            windows[w].0 += sim.state.bodies[0].fluid_force.z;
            windows[w].1 += 1;
            let p = &sim.state.particles;
            energy[w] = (0..p.len()).filter(|&i| p.kind[i] == Kind::Fluid).map(|i| 0.5 * p.vel[i].length_squared()).sum::<f64>();
        }
        if std::env::var_os("GAPDIAG").is_some() && s as f64 * dt > 1.0 {
            let p = &sim.state.particles;
            let c = held.position;
            let low = (0..p.len()).filter(|&i| p.kind[i] == Kind::Rigid).map(|i| p.pos[i].z).fold(f64::MAX, f64::min);
            let high = (0..p.len()).filter(|&i| p.kind[i] == Kind::Rigid).map(|i| p.pos[i].z).fold(f64::MIN, f64::max);
            for i in 0..p.len() {
                let r = ((p.pos[i].x - c.x).powi(2) + (p.pos[i].y - c.y).powi(2)).sqrt();
                if p.kind[i] == Kind::Fluid && p.pos[i].z < 0.01 {
                    if r < 0.02 {
                        diag[0] += p.pressure[i];
                        diag[1] += 1.0;
                    }
                    if r > 0.07 && p.pos[i].x > 0.02 && p.pos[i].x < 0.18 && p.pos[i].y > 0.02 && p.pos[i].y < 0.18 {
                        diag[2] += p.pressure[i];
                        diag[3] += 1.0;
                    }
                }
                if p.kind[i] == Kind::Rigid {
                    fit[0].add(p.pos[i].z, p.pressure[i]);
                }
                if p.kind[i] == Kind::Fluid && r > 0.07 && p.pos[i].z >= low - 1e-6 && p.pos[i].z <= high + 1e-6 {
                    fit[1].add(p.pos[i].z, p.pressure[i]);
                }
                if p.kind[i] == Kind::Rigid && p.pos[i].z < low + 1e-6 {
                    diag[4] += p.pressure[i];
                    diag[5] += 1.0;
                }
                if p.kind[i] == Kind::Fluid
                    && (p.pos[i].z - low).abs() < 0.005
                    && r > 0.07
                    && p.pos[i].x > 0.02
                    && p.pos[i].x < 0.18
                    && p.pos[i].y > 0.02
                    && p.pos[i].y < 0.18
                {
                    diag[6] += p.pressure[i];
                    diag[7] += 1.0;
                }
            }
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
    if fit[0].count() > 0 {
        eprintln!(
            "pressure slope / rho0 g over 1 s to the end: the body's particles {:.4}, the fluid away at the body's heights {:.4}",
            -fit[0].slope() / 9810.0,
            -fit[1].slope() / 9810.0
        );
    }
    if diag[1] > 0.0 {
        eprintln!(
            "gap {gap}: fluid below z = 0.01 under the body {:.1} Pa, away from it {:.1} Pa; the body's lowest layer {:.1} Pa, fluid at its height away {:.1} Pa",
            diag[0] / diag[1],
            diag[2] / diag[3],
            diag[4] / diag[5],
            diag[6] / diag[7].max(1.0)
        );
    }
    let late = windows[2..].iter().map(|w| w.0).sum::<f64>() / windows[2..].iter().map(|w| w.1).sum::<usize>() as f64 / buoyancy;
    let ke: Vec<String> = energy.iter().map(|e| format!("{:.2e}", e * 1000.0 * 1e-6)).collect();
    eprintln!("fluid kinetic energy at the end of each window (J): {}", ke.join(" "));
    let each: Vec<String> = windows.iter().map(|w| format!("{:.4}", w.0 / w.1 as f64 / buoyancy)).collect();
    eprintln!(
        "{shape}, {gradient:?}, gap {gap} cells, {n} particles: 0.25 s windows {}; 0.5-{duration} s {late:.4} of rho0 g V",
        each.join(" ")
    );
}

/// Issue 8's floating box, resolved in particles: a box 100 x 100 x 50 mm of density 500 in a
/// square tank `TANK` m wide (default 0.3) with `DEPTH` m of water (0.15), from the hydrostatic
/// start with its bottom on the lattice plane nearest Archimedes' draft (25 mm; metacentric
/// height 21 mm, so it floats upright) below the still level, run to `END` s (default 3) at `L0` (m, default 0.01; 0.005 is
/// the 2 % row); `DENSITY` (default 500) perturbs the runs of an ensemble. Opt-in; it prints and
/// asserts nothing:
/// `L0=0.005 TANK=0.2 DEPTH=0.1 END=2 cargo test --release -p emps-solver --test rigid_body floating_box_draft -- --ignored --nocapture`
/// (`DELTA` and `PACKING` set `density_diffusion` and `packing_correction`).
/// The draft is read from `FROM` s (default 1) on as the still level less the box's bottom (its
/// centre of mass less half its height, from the pose), with the level read two ways: by four
/// gauges between the box and the tank's corners, and from the pressure at four probes 3 cm
/// below the box's mid-draft (z + P / (rho0 g)). Results in docs/validation.md.
#[test]
#[ignore]
fn floating_box_draft() {
    let env = |name: &str, d: f64| std::env::var(name).ok().map(|v| v.parse::<f64>().unwrap()).unwrap_or(d);
    let l0 = env("L0", 0.01);
    let end = env("END", 3.0);
    let from = env("FROM", 1.0);
    let tank = env("TANK", 0.3);
    let depth = env("DEPTH", 0.15);
    let (side, height, density) = (0.1, 0.05, env("DENSITY", 500.0));
    let interior = Box3 { min: DVec3::ZERO, max: DVec3::new(tank, tank, depth + 0.1) };
    let cells = |x: f64| (x / l0).round() as i64;
    let draft0 = density / 1000.0 * height;
    // The bottom on the lattice plane nearest the draft at density 500 (the same start for every
    // run of an ensemble).
    let lo = [cells((tank - side) / 2.0), cells((tank - side) / 2.0), cells(depth - 0.5 * height)];
    let box_spec = body("box", block(lo, [cells(side), cells(side), cells(height)]), density);
    let (mut sim, _) = pool_at(l0, interior, depth, vec![box_spec], WallPressure::Extrapolated, true);
    // Density diffusion (its offsets then set by the first step) and the packing correction.
    sim.params.density_diffusion = env("DELTA", 0.0);
    sim.params.packing_correction = env("PACKING", 0.0);
    let (a, b) = (0.25 * (tank - side), tank - 0.25 * (tank - side));
    let corners = [(a, a), (b, a), (a, b), (b, b)];
    let (mut gauge, mut probe, mut bottom, mut tilt, mut n) = (0.0, 0.0, 0.0, 0.0f64, 0);
    let mut window = (0.0, 0.0, 0.0, 0);
    while sim.time() < end {
        sim.advance().unwrap();
        if sim.time() < from || !sim.state.step.is_multiple_of(10) {
            continue;
        }
        let b = &sim.state.bodies[0];
        let g = corners.iter().map(|&(x, y)| instruments::water_level(&sim, x, y, 1.5 * l0, 0.0).surface).sum::<f64>() / 4.0;
        let z = depth - 0.5 * draft0 - 0.03;
        let p = corners
            .iter()
            .map(|&(x, y)| z + instruments::point_value(&sim, DVec3::new(x, y, z), 2.0 * l0).pressure / (1000.0 * 9.81))
            .sum::<f64>()
            / 4.0;
        let bot = b.position.z - height / 2.0;
        gauge += g;
        probe += p;
        bottom += bot;
        tilt = tilt.max(b.orientation.angle_between(glam::DQuat::IDENTITY).to_degrees());
        n += 1;
        window = (window.0 + g, window.1 + p, window.2 + bot, window.3 + 1);
        if (sim.time() * 2.0).fract() < (sim.params.dt * 10.0 * 2.0) {
            let k = window.3 as f64;
            eprintln!(
                "t {:.2}: draft by gauges {:.5} m, by probes {:.5} m (levels {:.5}, {:.5}; bottom {:.5})",
                sim.time(),
                (window.0 - window.2) / k,
                (window.1 - window.2) / k,
                window.0 / k,
                window.1 / k,
                window.2 / k
            );
            window = (0.0, 0.0, 0.0, 0);
        }
    }
    let k = n as f64;
    let (gauge, probe, bottom) = (gauge / k, probe / k, bottom / k);
    eprintln!(
        "l0 {l0}, tank {tank} m, depth {depth} m: mean over {from}-{end} s: draft by gauges {:.5} m ({:.4} of {draft0}), by probes {:.5} m ({:.4}); levels {gauge:.5} / {probe:.5} m, bottom {bottom:.5} m, largest tilt {tilt:.2} degrees",
        gauge - bottom,
        (gauge - bottom) / draft0,
        probe - bottom,
        (probe - bottom) / draft0
    );
}
