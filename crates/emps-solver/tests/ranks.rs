//! One case split over several ranks (issue 10): bitwise the same particles and bodies as one
//! process, for any rank count. The ranks are threads exchanging through `LocalComm`; the MPI
//! binary uses the same decomposition over another `Comm`.

use std::sync::Arc;

use emps_solver::*;
use glam::DVec3;

/// A dam break released by a gate into a tank holding a heavy block: gate, body, contact, wall
/// extrapolation and migration between slabs all take part.
fn dam_break(
    slip: WallSlip,
    periodic: bool,
    along_y: bool,
    (delta, packing, packing_time): (f64, f64, f64),
) -> (Parameters, Particles, Vec<Motion>, Vec<RigidBody>, Box3) {
    let l0 = 0.01;
    // With `along_y` the same tank with x and y swapped (so the slabs are cut along y).
    let sw = |v: DVec3| if along_y { DVec3::new(v.y, v.x, v.z) } else { v };
    let b = |min: DVec3, max: DVec3| Box3 { min: sw(min), max: sw(max) };
    let interior = b(DVec3::ZERO, DVec3::new(0.32, 0.08, 0.2));
    let gate = GateSpec {
        region: b(DVec3::new(0.1, -0.03, 0.0), DVec3::new(0.11, 0.11, 0.25)),
        motion: Motion::Gate(Gate { velocity: DVec3::new(0.0, 0.0, 1.5), start_time: 0.01, travel: 0.2 }),
    };
    let cells = (0..3)
        .flat_map(|k| (0..3).flat_map(move |j| (0..3).map(move |i| if along_y { [2 + j, 20 + i, k] } else { [20 + i, 2 + j, k] })))
        .collect();
    let block = BodySpec {
        name: "block".into(),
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
        tank: Some(TankSpec { interior, wall_layers: 1, dummy_layers: 2, periodic_y: periodic }),
        fluids: vec![b(DVec3::ZERO, DVec3::new(0.1, 0.08, 0.15))],
        gates: if periodic { vec![] } else { vec![gate] },
        solids: vec![],
        bodies: if periodic { vec![] } else { vec![block] },
    };
    let (particles, gates, bodies, _) = build_scene(&spec).unwrap();
    let margin = DVec3::splat(0.04);
    let mut params = Parameters::new(l0, 2.0, interior.min - margin, interior.max + DVec3::new(0.04, 0.04, 0.1));
    if periodic {
        params.domain_min.y = interior.min.y;
        params.domain_max.y = interior.max.y;
        params.periodic_y = true;
    }
    params.wall_slip = slip;
    params.density_diffusion = delta;
    params.packing_correction = packing;
    params.packing_time = packing_time;
    (params, particles, gates, bodies, interior)
}

/// The state after `steps` on `ranks` ranks, gathered in the one-process order.
fn run(
    ranks: usize,
    steps: usize,
    slip: WallSlip,
    periodic: bool,
    along_y: bool,
    method: (f64, f64, f64),
) -> (Particles, Vec<RigidBody>, u64, Vec<CommStats>) {
    let make = || {
        let (params, particles, gates, bodies, interior) = dam_break(slip, periodic, along_y, method);
        let mut sim = Simulation::new(params, particles, gates, bodies).unwrap();
        sim.tank = Some(interior);
        sim
    };
    if ranks == 1 {
        let mut sim = make();
        for _ in 0..steps {
            sim.advance().unwrap();
        }
        return (sim.state.particles.clone(), sim.state.bodies.clone(), sim.sorts + sim.extra_sorts, vec![]);
    }
    let comms: Vec<Arc<dyn Comm>> = LocalComm::ranks(ranks).into_iter().map(|c| Arc::new(c) as Arc<dyn Comm>).collect();
    let results: Vec<_> = std::thread::scope(|s| {
        let handles: Vec<_> = comms
            .into_iter()
            .map(|comm| {
                s.spawn(move || {
                    let mut sim = make();
                    sim.distribute(comm).unwrap();
                    for _ in 0..steps {
                        sim.advance().unwrap();
                    }
                    let stats = sim.comm_stats();
                    let view = sim.gathered();
                    (view.map(|v| (v.state.particles.clone(), v.state.bodies.clone(), v.sorts + v.extra_sorts)), stats)
                })
            })
            .collect();
        handles.into_iter().map(|h| h.join().unwrap()).collect()
    });
    let stats = results.iter().map(|r| r.1).collect();
    let (p, b, sorts) = results.into_iter().find_map(|r| r.0).unwrap();
    (p, b, sorts, stats)
}

fn same_bits(a: &Particles, b: &Particles) {
    assert_eq!(a.len(), b.len());
    let bits = |v: DVec3| v.to_array().map(f64::to_bits);
    let by_id = |p: &Particles| {
        let mut v: Vec<usize> = (0..p.len()).collect();
        v.sort_by_key(|&i| p.id[i]);
        v
    };
    let (ia, ib) = (by_id(a), by_id(b));
    let differ: Vec<u32> = ia
        .iter()
        .zip(&ib)
        .filter(|(&i, &j)| bits(a.pos[i]) != bits(b.pos[j]) || bits(a.vel[i]) != bits(b.vel[j]))
        .map(|(&i, _)| a.id[i])
        .collect();
    assert!(differ.is_empty(), "{} particles differ, the first {:?}", differ.len(), &differ[..differ.len().min(10)]);
    let first = (0..a.len()).find(|&i| a.id[i] != b.id[i]);
    assert!(first.is_none(), "particle order differs from index {first:?}");
    for i in 0..a.len() {
        assert_eq!(a.pressure[i].to_bits(), b.pressure[i].to_bits(), "pressure of particle {}", a.id[i]);
        assert_eq!(a.number_density[i].to_bits(), b.number_density[i].to_bits(), "n of particle {}", a.id[i]);
    }
    let offsets = |p: &Particles| p.density_offset.iter().map(|o| o.to_bits()).collect::<Vec<_>>();
    assert_eq!(offsets(a), offsets(b), "density offsets");
    let averages = |p: &Particles| p.packing_average.iter().flatten().map(|c| c.to_bits()).collect::<Vec<_>>();
    assert_eq!(averages(a), averages(b), "packing averages");
}

#[test]
fn a_dam_break_with_a_gate_and_a_block_gives_the_same_bits_on_two_and_three_ranks() {
    let steps = 500;
    let (p1, b1, sorts, _) = run(1, steps, WallSlip::Study, false, false, (0.0, 0.0, 0.0));
    // The surge has reached the block and the grid was rebuilt along the way.
    assert!(b1[0].fluid_force.length() > 0.0 && sorts > 3, "sorts {sorts}");
    for ranks in [2, 3] {
        let (p, b, s, stats) = run(ranks, steps, WallSlip::Study, false, false, (0.0, 0.0, 0.0));
        same_bits(&p1, &p);
        assert_eq!(b1, b, "bodies on {ranks} ranks");
        assert_eq!(s, sorts);
        // Every rank owned particles and exchanged some.
        assert!(stats.iter().all(|s| s.owned > 0 && s.halo > 0 && s.bytes_sent > 0 && s.slab_axis == 0), "{stats:?}");
        eprintln!("{ranks} ranks: {stats:?}");
    }
}

/// The gated dam break with `method` (delta, packing, packing time) on 2 and 3 ranks gives `one`'s particles,
/// bodies and rebuild count (one process's run of the same).
fn same_on_two_and_three_ranks(steps: usize, method: (f64, f64, f64), one: (&Particles, &[RigidBody], u64)) {
    for ranks in [2, 3] {
        let (p, b, s, _) = run(ranks, steps, WallSlip::Study, false, false, method);
        same_bits(one.0, &p);
        assert_eq!(one.1, &b[..], "bodies on {ranks} ranks");
        assert_eq!(s, one.2);
    }
}

/// Density diffusion reads its neighbours' densities with their offsets, across the slabs' seams,
/// and the offsets travel with their particles between slabs.
#[test]
fn density_diffusion_gives_the_same_bits_on_two_and_three_ranks() {
    let steps = 400;
    let (p1, b1, sorts, _) = run(1, steps, WallSlip::Study, false, false, (0.1, 0.0, 0.0));
    assert!(sorts > 3, "sorts {sorts}");
    // The offsets have grown from the start's (which only lift the surface to n0) and differ in
    // sign: the diffusion took steps.
    let (neg, pos) = (p1.density_offset.iter().any(|&o| o < -1e-6), p1.density_offset.iter().any(|&o| o > 1e-6));
    assert!(neg && pos, "offsets {:?}", &p1.density_offset[..10]);
    let (p0, _, _, _) = run(1, steps, WallSlip::Study, false, false, (0.0, 0.0, 0.0));
    assert_ne!(p0.pos, p1.pos, "the option changes the flow");
    same_on_two_and_three_ranks(steps, (0.1, 0.0, 0.0), (&p1, &b1, sorts));
}

/// The packing correction's mean reads the fluid neighbours' sums across the slabs' seams, the
/// block's and the gate's neighbours among them.
#[test]
fn the_packing_correction_gives_the_same_bits_on_two_and_three_ranks() {
    let steps = 400;
    let (p1, b1, sorts, _) = run(1, steps, WallSlip::Study, false, false, (0.1, 0.08, 0.0));
    assert!(sorts > 3, "sorts {sorts}");
    let (p0, _, _, _) = run(1, steps, WallSlip::Study, false, false, (0.1, 0.0, 0.0));
    assert_ne!(p0.pos, p1.pos, "the option changes the flow");
    same_on_two_and_three_ranks(steps, (0.1, 0.08, 0.0), (&p1, &b1, sorts));
    // Free-slip walls' terms enter the sums projected on their normals.
    let (f1, _, _, _) = run(1, 300, WallSlip::Free, true, false, (0.1, 0.08, 0.0));
    let (f2, _, _, _) = run(2, 300, WallSlip::Free, true, false, (0.1, 0.08, 0.0));
    same_bits(&f1, &f2);
}

/// The packing correction's running averages (`packing_time`) travel with their particles
/// between slabs and come back in the gather: the same bits on 2 and 3 ranks.
#[test]
fn the_packing_corrections_running_average_gives_the_same_bits_on_two_and_three_ranks() {
    // By 400 steps the surge has spread thin: every fluid particle is then near the surface
    // (where the average is reset to zero).
    let steps = 250;
    let method = (0.1, 0.08, 0.05);
    let (p1, b1, sorts, _) = run(1, steps, WallSlip::Study, false, false, method);
    assert!(sorts > 3, "sorts {sorts}");
    assert_eq!(p1.packing_average.len(), p1.len());
    let set = p1.packing_average.iter().filter(|a| a.iter().any(|c| *c != 0.0)).count();
    eprintln!("{set} particles with an average, {sorts} rebuilds");
    assert!(set > 100, "{set} particles with an average");
    let (p0, _, _, _) = run(1, steps, WallSlip::Study, false, false, (0.1, 0.08, 0.0));
    assert_ne!(p0.pos, p1.pos, "the average changes the flow");
    same_on_two_and_three_ranks(steps, method, (&p1, &b1, sorts));
}

#[test]
fn free_slip_in_a_periodic_tank_gives_the_same_bits_on_two_ranks() {
    let steps = 300;
    let (p1, _, _, _) = run(1, steps, WallSlip::Free, true, false, (0.0, 0.0, 0.0));
    let (p2, _, _, _) = run(2, steps, WallSlip::Free, true, false, (0.0, 0.0, 0.0));
    same_bits(&p1, &p2);
}

#[test]
fn a_tank_longer_in_y_is_cut_along_y_with_the_same_bits() {
    let steps = 300;
    let (p1, b1, _, _) = run(1, steps, WallSlip::Study, false, true, (0.0, 0.0, 0.0));
    let (p2, b2, _, stats) = run(2, steps, WallSlip::Study, false, true, (0.0, 0.0, 0.0));
    assert!(stats.iter().all(|s| s.slab_axis == 1 && s.halo > 0), "{stats:?}");
    same_bits(&p1, &p2);
    assert_eq!(b1, b2);
}

#[test]
fn more_ranks_than_cells_along_x_is_refused() {
    let (params, particles, gates, bodies, _) = dam_break(WallSlip::Study, false, false, (0.0, 0.0, 0.0));
    let mut sim = Simulation::new(params, particles, gates, bodies).unwrap();
    let comm = LocalComm::ranks(1000).into_iter().next().unwrap();
    // A lone rank of a thousand: the refusal comes before any exchange.
    match sim.distribute(Arc::new(comm)) {
        Err(SetupError::TooManyRanks { ranks: 1000, columns }) => assert!(columns < 1000),
        other => panic!("{:?}", other.err()),
    }
}
