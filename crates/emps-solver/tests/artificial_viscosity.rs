//! The artificial viscosity (`Parameters::artificial_viscosity`, see the viscosity module): it
//! keeps momentum, leaves a rigid rotation alone (its pairs act along their lines), and takes
//! the energy out of a blob of water whose particles jostle.

use emps_solver::*;
use glam::DVec3;

/// A free blob of 8 x 8 x 8 fluid particles (l0 = 10 mm) in zero gravity, its particles given
/// `velocity(position)`, with the study's pressure gradient.
fn blob(alpha: f64, velocity: impl Fn(DVec3) -> DVec3) -> Simulation {
    blob_of(8, alpha, velocity)
}

/// The same with `side` x `side` x `side` particles.
fn blob_of(side: usize, alpha: f64, velocity: impl Fn(DVec3) -> DVec3) -> Simulation {
    let l0 = 0.01;
    let spec = SceneSpec {
        spacing: l0,
        origin: DVec3::ZERO,
        tank: None,
        fluids: vec![Box3 { min: DVec3::ZERO, max: DVec3::splat(side as f64 * l0) }],
        gates: vec![],
        solids: vec![],
        bodies: vec![],
    };
    let (mut particles, gates, bodies, _) = build_scene(&spec).unwrap();
    for i in 0..particles.len() {
        particles.vel[i] = velocity(particles.pos[i]);
    }
    let mut params = Parameters::new(l0, 1.0, DVec3::splat(-0.5), DVec3::splat(0.6));
    params.gravity = DVec3::ZERO;
    params.artificial_viscosity = alpha;
    // The study's gradient, whose pairs exchange equal and opposite forces (the corrected one
    // normalises each particle by its own sum), so that the momentum is kept to rounding.
    params.gradient = GradientForm::Study;
    Simulation::new(params, particles, gates, bodies).unwrap()
}

/// A deterministic jostle of up to 0.1 m/s per component.
fn jostle(p: DVec3) -> DVec3 {
    let h = |k: f64| ((p.x * 7.31 + p.y * 13.7 + p.z * 5.3 + k) * 1000.0).sin() * 0.1;
    DVec3::new(h(0.1), h(0.2), h(0.3))
}

/// The fluid's momentum and kinetic energy per unit particle mass.
fn momentum(sim: &Simulation) -> (DVec3, f64) {
    let p = &sim.state.particles;
    let (mut linear, mut energy) = (DVec3::ZERO, 0.0);
    for i in 0..p.len() {
        if p.kind[i] == Kind::Fluid {
            linear += p.vel[i];
            energy += 0.5 * p.vel[i].length_squared();
        }
    }
    (linear, energy)
}

#[test]
fn the_artificial_viscosity_keeps_momentum_and_takes_out_the_jostle() {
    let mut plain = blob(0.0, jostle);
    let mut damped = blob(0.05, jostle);
    let (l0, e0) = momentum(&damped);
    for _ in 0..40 {
        plain.advance().unwrap();
        damped.advance().unwrap();
    }
    let (l1, e1) = momentum(&damped);
    let (_, plain_energy) = momentum(&plain);
    // Sums of 512 velocities of 0.1 m/s: kept to rounding.
    assert!((l1 - l0).length() < 1e-10, "momentum {l0} -> {l1}");
    assert!(e1 < 0.7 * plain_energy, "energy {e0} -> {e1} damped, {plain_energy} without");
    assert!(plain_energy > 0.8 * e0, "without damping the jostle keeps much of its energy: {e0} -> {plain_energy}");
}

/// The largest difference in velocity after one step between a blob with and one without the
/// artificial viscosity, its particles started at `velocity(position)`.
fn damped_by(velocity: impl Fn(DVec3) -> DVec3 + Copy) -> f64 {
    let mut plain = blob(0.0, velocity);
    let mut damped = blob(0.05, velocity);
    plain.advance().unwrap();
    damped.advance().unwrap();
    let (a, b) = (&plain.state.particles, &damped.state.particles);
    (0..a.len()).map(|i| (a.vel[i] - b.vel[i]).length()).fold(0.0, f64::max)
}

#[test]
fn the_artificial_viscosity_leaves_a_rigid_rotation_alone() {
    let centre = DVec3::splat(0.04);
    let omega = DVec3::new(0.3, -0.5, 1.0);
    // Speeds are up to 0.05 m/s; the damping's pairs see (omega x d) . d, zero but for rounding.
    let worst = damped_by(|p| omega.cross(p - centre));
    assert!(worst < 1e-12, "a rigid rotation was damped by {worst} m/s");
    // ...whereas a compression of the same speeds is damped.
    let worst = damped_by(|p| centre - p);
    assert!(worst > 1e-4, "a compression was not damped ({worst} m/s)");
}

#[test]
fn the_artificial_viscosity_gives_the_same_bits_on_one_and_two_threads() {
    let run = |threads: usize| {
        let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
        pool.install(|| {
            // 4 096 particles: eight chunks of the passes, so two threads share the work.
            let mut sim = blob_of(16, 0.05, jostle);
            for _ in 0..20 {
                sim.advance().unwrap();
            }
            sim.state.particles.vel.iter().flat_map(|v| v.to_array().map(f64::to_bits)).collect::<Vec<u64>>()
        })
    };
    assert!(run(1) == run(2), "velocities differ between one and two threads");
}
