//! Armour layers: blocks laid with random orientations, dropped in air until they rest, then put
//! into the water; the same bits on every thread count.

use emps_solver::armour::{lay, place_bodies, settle, Clearance, SettleOptions};
use emps_solver::*;
use glam::DVec3;

const L0: f64 = 0.01;

/// A tank 0.3 x 0.2 x 0.3 m, without water, with `count` 4 x 4 x 2 bricks dropped from its upper
/// half, settled.
fn settled(count: usize, seed: u64) -> (SceneSpec, Simulation, armour::SettleReport) {
    let interior = Box3 { min: DVec3::ZERO, max: DVec3::new(0.3, 0.2, 0.3) };
    let spec = SceneSpec {
        spacing: L0,
        origin: DVec3::ZERO,
        tank: Some(TankSpec { interior, wall_layers: 2, dummy_layers: 2, periodic_y: false }),
        fluids: vec![Box3 { min: DVec3::ZERO, max: DVec3::new(0.3, 0.2, 0.12) }],
        gates: vec![],
        solids: vec![],
        bodies: vec![],
    };
    let (mut particles, gates, mut bodies, _) = build_dry_scene(&spec).unwrap();
    let mut cells = Vec::new();
    for k in 0..2 {
        for j in 0..4 {
            for i in 0..4 {
                cells.push(L0 * DVec3::new(i as f64, j as f64, k as f64));
            }
        }
    }
    let brick = RigidBody::new("brick", &cells, 0, L0, 2300.0, None, 0.6);
    let region = Box3 { min: DVec3::new(0.0, 0.0, 0.12), max: DVec3::new(0.3, 0.2, 0.3) };
    bodies.extend(lay(&brick, "brick", count, &region, seed, L0).unwrap());
    place_bodies(&mut particles, &mut bodies, 0, L0, Clearance::Refuse).unwrap();
    let mut params = Parameters::new(L0, (2.0f64 * 9.81 * 0.12).sqrt(), DVec3::splat(-0.1), DVec3::new(0.4, 0.3, 0.6));
    params.dt = params.auto_dt();
    let mut sim = Simulation::new(params, particles, gates, bodies).unwrap();
    sim.tank = Some(interior);
    let report = settle(&mut sim, &SettleOptions::default()).unwrap();
    (spec, sim, report)
}

#[test]
fn dropped_blocks_come_to_rest_on_the_floor_and_go_into_the_water() {
    let (spec, mut sim, report) = settled(4, 11);
    assert!(report.settled, "{report:?}");
    assert!(report.max_speed < 1e-3 && report.time < 5.0, "{report:?}");
    let bodies = sim.state.bodies.clone();
    for b in &bodies {
        // A brick ends on one of its faces (at least the 8 particles of its smallest face on
        // the floor, their centres about l0 / 2 above it), not on an edge or a corner; none
        // below the floor, none above its largest size.
        let z: Vec<f64> = (0..b.offsets.len()).map(|k| b.particle_state(k).0.z).collect();
        let (lo, hi) = (z.iter().cloned().fold(f64::MAX, f64::min), z.iter().cloned().fold(f64::MIN, f64::max));
        let on_floor = z.iter().filter(|&&z| z < 0.6 * L0).count();
        assert!(lo > 0.2 * L0, "{}: lowest particle at {lo}", b.name);
        assert!(on_floor >= 8, "{}: {on_floor} particles on the floor (on an edge?)", b.name);
        assert!(hi < 4.0 * L0, "{}: highest particle at {hi}", b.name);
        assert_eq!(b.velocity, DVec3::ZERO);
        // Its friction springs are kept (it rests on contacts).
        assert!(!b.springs.is_empty(), "{}", b.name);
    }
    // Into the water: no fluid particle closer than l0 to a block, the rest of the lattice kept.
    let (mut particles, _, _, _) = build_scene(&spec).unwrap();
    let fluid_before = particles.counts()[Kind::Fluid as usize];
    let mut placed = bodies.clone();
    let removed = place_bodies(&mut particles, &mut placed, 0, L0, Clearance::RemoveFluid).unwrap();
    assert_eq!(particles.counts()[Kind::Fluid as usize], fluid_before - removed);
    // Each brick covers 32 cells of water; its particles are off the lattice, so it clears a
    // few more points than that, never fewer.
    assert!((4 * 32..4 * 32 * 2).contains(&removed), "{removed}");
    // The springs follow into the water: the same contacts, keyed by the new ids, each other
    // particle at the same place as before (a tank face as it was).
    let old_first: Vec<u32> = bodies.iter().map(|b| b.first_id).collect();
    armour::carry_springs(&mut placed, &old_first, &sim.state.particles, &particles);
    let at = |p: &Particles, id: u32| p.id.iter().position(|&i| i == id).map(|i| (p.pos[i], p.kind[i]));
    for (old, new) in bodies.iter().zip(&placed) {
        assert_eq!(old.springs.len(), new.springs.len(), "{}", old.name);
        for (a, b) in old.springs.iter().zip(&new.springs) {
            assert_eq!(a.stretch, b.stretch);
            assert_eq!(at(&sim.state.particles, a.particle).unwrap().1, Kind::Rigid);
            assert_eq!(b.particle - new.first_id, a.particle - old.first_id);
            if a.other >= u32::MAX - 4 {
                assert_eq!(a.other, b.other);
            } else {
                let (x, k) = at(&sim.state.particles, a.other).unwrap();
                let (y, l) = at(&particles, b.other).unwrap();
                assert_eq!(k, l);
                if k != Kind::Rigid {
                    assert_eq!(x, y);
                }
            }
        }
    }
    // A step in the water runs (the bodies are valid in the new particle set).
    let mut wet = Simulation::new(sim.params, particles, vec![], placed).unwrap();
    wet.tank = sim.tank;
    wet.advance().unwrap();
    // The settled state continues as it was: one more dry step barely moves a brick.
    sim.advance().unwrap();
    for (a, b) in sim.state.bodies.iter().zip(&bodies) {
        assert!((a.position - b.position).length() < 1e-5, "{}", a.name);
    }
}

#[test]
fn settling_gives_the_same_bits_on_one_and_two_threads_and_the_seed_decides_the_layer() {
    let run = |threads: usize, seed: u64| {
        let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
        pool.install(|| {
            let (_, sim, report) = settled(3, seed);
            (sim.state.bodies.iter().map(|b| (b.position, b.orientation)).collect::<Vec<_>>(), report)
        })
    };
    let (one, r1) = run(1, 5);
    let (two, r2) = run(2, 5);
    assert_eq!(one, two);
    assert_eq!(r1, r2);
    let (other, _) = run(2, 6);
    assert_ne!(one, other);
}
