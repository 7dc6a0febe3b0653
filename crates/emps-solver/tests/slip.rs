//! Free-slip walls (crate::slip): water sliding along a wall keeps its speed, still water keeps
//! its hydrostatic pressure and its weight on the floor, and the results do not depend on the
//! thread count.

use emps_solver::*;
use glam::DVec3;

/// A tank with 2 wall and 2 dummy layers holding water from its lower corner to `water`.
fn water_in_tank(l0: f64, interior: Box3, water: DVec3, periodic_y: bool) -> (Particles, Vec<Motion>, Vec<RigidBody>) {
    let spec = SceneSpec {
        spacing: l0,
        origin: DVec3::ZERO,
        tank: Some(TankSpec { interior, wall_layers: 2, dummy_layers: 2, periodic_y }),
        fluids: vec![Box3 { min: DVec3::ZERO, max: water }],
        gates: vec![],
        solids: vec![],
        bodies: vec![],
    };
    let (particles, gates, bodies, _) = build_scene(&spec).unwrap();
    (particles, gates, bodies)
}

/// A layer of water 0.04 m deep in a tank 0.06 m long and periodic across its 0.08 m width,
/// sliding across (along y, parallel to the floor and both end walls) at `speed`.
fn sliding_layer(slip: WallSlip, speed: f64) -> Simulation {
    let l0 = 0.01;
    let interior = Box3 { min: DVec3::ZERO, max: DVec3::new(0.06, 0.08, 0.08) };
    let (mut particles, gates, bodies) = water_in_tank(l0, interior, DVec3::new(0.06, 0.08, 0.04), true);
    for i in 0..particles.len() {
        if particles.kind[i] == Kind::Fluid {
            particles.vel[i] = DVec3::new(0.0, speed, 0.0);
        }
    }
    let margin = DVec3::new(0.05, 0.0, 0.05);
    let mut params = Parameters::new(l0, 1.0, interior.min - margin, interior.max + margin);
    params.periodic_y = true;
    params.wall_slip = slip;
    Simulation::new(params, particles, gates, bodies).unwrap()
}

fn mean_fluid_velocity(sim: &Simulation) -> DVec3 {
    let p = &sim.state.particles;
    let (sum, n) = (0..p.len()).filter(|&i| p.kind[i] == Kind::Fluid).fold((DVec3::ZERO, 0), |(s, n), i| (s + p.vel[i], n + 1));
    sum / n as f64
}

#[test]
fn water_sliding_along_free_slip_walls_keeps_its_speed() {
    let speed = 0.1;
    let mut kept = Vec::new();
    for slip in [WallSlip::Free, WallSlip::Study] {
        let mut sim = sliding_layer(slip, speed);
        while sim.time() < 0.5 {
            sim.advance().unwrap();
        }
        kept.push(mean_fluid_velocity(&sim).y / speed);
    }
    eprintln!("speed kept after 0.5 s: free slip {:.4}, study's walls {:.4}", kept[0], kept[1]);
    // Free slip: only the (tiny) viscosity and the particles' own disorder take momentum away.
    assert!(kept[0] > 0.97, "free slip kept {:.3} of the speed", kept[0]);
    // The study's walls drag the layer: what the free-slip walls mend.
    assert!(kept[1] < kept[0] - 0.05, "study's walls kept {:.3}, free slip {:.3}", kept[1], kept[0]);
}

#[test]
fn free_slip_still_water_holds_its_weight_and_pressure() {
    let l0 = 0.01;
    let (depth, width) = (0.1, 0.1);
    let interior = Box3 { min: DVec3::ZERO, max: DVec3::new(width, width, depth + 0.05) };
    let (particles, gates, bodies) = water_in_tank(l0, interior, DVec3::new(width, width, depth), false);
    let margin = DVec3::splat(5.0 * l0);
    let mut params =
        Parameters::new(l0, (2.0 * 9.81 * depth).sqrt(), interior.min - margin, interior.max + margin + DVec3::new(0.0, 0.0, depth));
    params.wall_slip = WallSlip::Free;
    let mut sim = Simulation::new(params, particles, gates, bodies).unwrap();
    let weight = 1000.0 * 9.81 * depth * width * width;
    let (mut floor, mut side, mut bottom, mut samples) = (0.0, DVec3::ZERO, 0.0, 0);
    while sim.time() < 1.0 {
        sim.advance().unwrap();
        if sim.time() > 0.5 {
            let below = DVec3::new(-0.1, -0.1, -0.1);
            let load = instruments::wall_load(&sim, below, DVec3::new(0.2, 0.2, 0.0), |j| sim.state.particles.pos[j].z < 0.0, DVec3::ZERO);
            floor -= load.force.z;
            // The x_min wall above the floor.
            let wall = instruments::wall_load(
                &sim,
                below,
                DVec3::new(0.0, 0.2, 0.2),
                |j| sim.state.particles.pos[j].x < 0.0 && sim.state.particles.pos[j].z > 0.0,
                DVec3::ZERO,
            );
            side += wall.force;
            let p = &sim.state.particles;
            let low: Vec<usize> = (0..p.len()).filter(|&i| p.kind[i] == Kind::Fluid && p.pos[i].z < 0.03).collect();
            bottom += low.iter().map(|&i| p.pressure[i] / (1000.0 * 9.81 * (depth - p.pos[i].z))).sum::<f64>() / low.len() as f64;
            samples += 1;
        }
    }
    let (floor, side, bottom) = (floor / samples as f64, side / samples as f64, bottom / samples as f64);
    eprintln!("floor {floor:.3} N (weight {weight:.3}), x_min wall {side} N, bottom layers {bottom:.4} of rho0 g h");
    // The floor carries the water's weight: the side walls take none of it, being free-slip, and
    // are pushed by the hydrostatic force rho0 g h^2 / 2 per width.
    assert!((floor / weight - 1.0).abs() < 0.02, "floor load {floor:.3} N against the weight {weight:.3} N");
    assert!(side.z.abs() < 0.002 * weight && side.y.abs() < 0.002 * weight, "x_min wall: {side}");
    let thrust = 1000.0 * 9.81 * depth * depth / 2.0 * width;
    assert!((-side.x / thrust - 1.0).abs() < 0.06, "x_min wall pushed by {:.3} N against {thrust:.3} N", -side.x);
    // The pressure near the floor is hydrostatic to a few per cent (METHOD.md 5a: the fluid's own
    // pressure sits a few per cent below rho0 g h on the study's walls too).
    assert!((0.9..1.05).contains(&bottom), "bottom layers read {bottom:.3} of rho0 g h");
    // Nothing came out of the tank.
    assert_eq!(sim.state.removed, [0; 4]);
}

#[test]
fn free_slip_results_do_not_depend_on_the_thread_count() {
    let run = |threads: usize| {
        let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
        pool.install(|| {
            let mut sim = sliding_layer(WallSlip::Free, 0.1);
            for _ in 0..150 {
                sim.advance().unwrap();
            }
            (sim.state.particles.pos.clone(), sim.state.particles.vel.clone(), sim.state.particles.pressure.clone())
        })
    };
    let (a, b) = (run(1), run(2));
    let bits = |v: &[DVec3]| v.iter().flat_map(|x| x.to_array().map(f64::to_bits)).collect::<Vec<_>>();
    assert_eq!(bits(&a.0), bits(&b.0));
    assert_eq!(bits(&a.1), bits(&b.1));
    assert_eq!(a.2.iter().map(|x| x.to_bits()).collect::<Vec<_>>(), b.2.iter().map(|x| x.to_bits()).collect::<Vec<_>>());
}

/// Still water in a tank periodic across y: the instruments read the same wherever they stand,
/// on the seam as in the middle. A floor strip straddling the seam carries the load of a strip
/// in the middle, the whole floor carries the water's weight, a point on the seam sees as much
/// fluid as one in the middle, and a gauge on the seam reads the same level.
#[test]
fn instruments_read_across_a_periodic_seam() {
    let l0 = 0.01;
    let (length, width, depth) = (0.1, 0.08, 0.06);
    let interior = Box3 { min: DVec3::ZERO, max: DVec3::new(length, width, depth + 0.04) };
    let (mut particles, gates, bodies) = water_in_tank(l0, interior, DVec3::new(length, width, depth), true);
    let margin = DVec3::new(0.05, 0.0, 0.05);
    let mut params = Parameters::new(l0, (2.0 * 9.81 * depth).sqrt(), interior.min - margin, interior.max + margin);
    params.periodic_y = true;
    params.wall_slip = WallSlip::Free;
    initial::hydrostatic(&mut particles, DVec3::ZERO, &params).unwrap();
    let mut sim = Simulation::new(params, particles, gates, bodies).unwrap();
    let floor = |p: &Particles, j: usize| !p.kind[j].moves_freely() && p.pos[j].z < 0.0;
    // Floor strips 2 spacings wide (in y), a quarter of the period: one in the middle, one
    // across the seam at y = 0.
    let strip = |p: &Particles, j: usize, y0: f64| floor(p, j) && (p.pos[j].y - y0).rem_euclid(width) < 2.0 * l0;
    let (below, above) = (DVec3::new(-0.1, -0.1, -0.1), DVec3::new(0.2, 0.2, 0.0));
    let (mut middle, mut seam, mut whole, mut samples) = (0.0, 0.0, 0.0, 0);
    // Averaged over 0.2 to 0.6 s: the load rings by a third about its mean at this size.
    while sim.time() < 0.6 {
        sim.advance().unwrap();
        if sim.time() > 0.2 && sim.state.step.is_multiple_of(4) {
            let p = &sim.state.particles;
            middle += instruments::wall_load(&sim, below, above, |j| strip(p, j, 0.03), DVec3::ZERO).force.z;
            seam += instruments::wall_load(&sim, below, above, |j| strip(p, j, -l0), DVec3::ZERO).force.z;
            whole += instruments::wall_load(&sim, below, above, |j| floor(p, j), DVec3::ZERO).force.z;
            samples += 1;
        }
    }
    let (middle, seam, whole) = (middle / samples as f64, seam / samples as f64, whole / samples as f64);
    let weight = 1000.0 * 9.81 * depth * length * width;
    eprintln!("floor strips: middle {middle:.4} N, across the seam {seam:.4} N; whole floor {whole:.4} N, weight {weight:.4} N");
    assert!((seam / middle - 1.0).abs() < 0.02, "strip across the seam {seam:.4} N, in the middle {middle:.4} N");
    assert!((-whole / weight - 1.0).abs() < 0.03, "whole floor {:.4} N against the weight {weight:.4} N", -whole);
    // Points at mid-depth: as much fluid around one on the seam as around one in the middle.
    let (a, b) = (DVec3::new(0.05, 0.035, 0.03), DVec3::new(0.05, 0.0, 0.03));
    let (pa, pb) = (instruments::point_value(&sim, a, 2.0 * l0), instruments::point_value(&sim, b, 2.0 * l0));
    eprintln!("points: middle {:.1} Pa weight {:.3}, seam {:.1} Pa weight {:.3}", pa.pressure, pa.weight, pb.pressure, pb.weight);
    assert!((pb.weight / pa.weight - 1.0).abs() < 0.05, "weight on the seam {:.3}, in the middle {:.3}", pb.weight, pa.weight);
    assert!((pb.pressure / pa.pressure - 1.0).abs() < 0.03, "pressure on the seam {:.1}, in the middle {:.1}", pb.pressure, pa.pressure);
    // Gauges in the middle and on the seam, with a radius that reaches across it.
    let (la, lb) = (instruments::water_level(&sim, 0.05, 0.035, 1.5 * l0, 0.0), instruments::water_level(&sim, 0.05, 0.0, 1.5 * l0, 0.0));
    eprintln!("levels: middle {:.4} m, seam {:.4} m", la.surface, lb.surface);
    assert!((la.surface - lb.surface).abs() < 0.25 * l0, "level on the seam {:.4}, in the middle {:.4}", lb.surface, la.surface);
}
