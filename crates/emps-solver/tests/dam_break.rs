//! Dam break against experiments (METHOD.md section 9): the surge-front position Z = z / a
//! against T = t sqrt(2 g / a) for a column of width a and height 2a, compared with Martin and
//! Moyce (1952) and Koshizuka et al. (1995) from ../shared/validation, as a time-aligned
//! comparison (one shift in T) and as the late front speed dZ/dT.

use std::path::PathBuf;

mod common;

use common::Fit;
use emps_solver::*;
use glam::DVec3;

fn read_csv(name: &str) -> Option<Vec<(f64, f64)>> {
    let path = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../../shared/validation").join(name);
    let text = std::fs::read_to_string(&path).ok()?;
    Some(
        text.lines()
            .skip(1)
            .filter_map(|l| {
                let mut it = l.split(',').map(|v| v.trim().parse::<f64>());
                Some((it.next()?.ok()?, it.next()?.ok()?))
            })
            .collect(),
    )
}

/// The surge front, (T, Z), two ways: the leading edge of the farthest fluid particle, and the
/// gauge-based front probe along the slab's middle line ([`instruments::front`]).
struct Fronts {
    farthest: Vec<(f64, f64)>,
    gauged: Vec<(f64, f64)>,
}

/// Runs a column of width `a`, height 2a, `cells` particles across a, in a slab `thickness`
/// particles thick (y), released at t = 0 from the lattice or its hydrostatic state; returns
/// the fronts and the fluid counts.
fn run_dam_break(
    a: f64,
    cells: usize,
    thickness: usize,
    t_end: f64,
    initial: initial::InitialState,
    slip: WallSlip,
    defaults: bool,
) -> (Fronts, usize, usize) {
    let l0 = a / cells as f64;
    let width = thickness as f64 * l0;
    let interior = Box3 { min: DVec3::ZERO, max: DVec3::new(5.0 * a, width, (2.2 * a / l0).round() * l0) };
    let spec = SceneSpec {
        spacing: l0,
        origin: DVec3::ZERO,
        tank: Some(TankSpec { interior, wall_layers: 2, dummy_layers: 2, periodic_y: false }),
        fluids: vec![Box3 { min: DVec3::ZERO, max: DVec3::new(a, width, 2.0 * a) }],
        gates: vec![],
        solids: vec![],
        bodies: vec![],
    };
    let (mut particles, gates, bodies, report) = build_scene(&spec).unwrap();
    let u_max = (2.0 * 9.81 * 2.0 * a).sqrt();
    let margin = DVec3::splat(6.0 * l0);
    let mut params = Parameters::new(l0, u_max, interior.min - margin, interior.max + margin + DVec3::new(0.0, 0.0, 2.0 * a));
    params.wall_slip = slip;
    if defaults {
        // The case file's defaults beyond the study's method.
        params.density_diffusion = params::DEFAULT_DENSITY_DIFFUSION;
        params.packing_correction = params::DEFAULT_PACKING_CORRECTION;
    }
    if initial == initial::InitialState::Hydrostatic {
        initial::hydrostatic(&mut particles, spec.origin, &params).unwrap();
    }
    let mut sim = Simulation::new(params, particles, gates, bodies).unwrap();
    let scale = (2.0 * 9.81 / a).sqrt();
    let every = ((0.02 / scale) / sim.params.dt).round().max(1.0) as u64;
    let mut fronts = Fronts { farthest: vec![(0.0, 1.0)], gauged: vec![(0.0, 1.0)] };
    let start = glam::DVec2::new(0.5 * l0, 0.5 * width);
    while sim.time() * scale < t_end {
        sim.advance().unwrap();
        if sim.state.step.is_multiple_of(every) {
            let p = &sim.state.particles;
            let x = (0..p.len()).filter(|&i| p.kind[i] == Kind::Fluid).map(|i| p.pos[i].x).fold(0.0, f64::max) + 0.5 * l0;
            fronts.farthest.push((sim.time() * scale, x / a));
            let f = instruments::front(&sim, start, glam::DVec2::X, interior.max.x - start.x, 1.5 * l0, 0.5 * l0, 0.0);
            fronts.gauged.push((sim.time() * scale, (start.x + f.distance) / a));
        }
    }
    (fronts, report.counts[0], sim.state.particles.counts()[0])
}

/// Simulated Z at T by linear interpolation.
fn z_at(sim: &[(f64, f64)], t: f64) -> f64 {
    let k = sim.partition_point(|p| p.0 < t).clamp(1, sim.len() - 1);
    let (a, b) = (sim[k - 1], sim[k]);
    a.1 + (b.1 - a.1) * (t - a.0) / (b.0 - a.0)
}

/// Best single shift in T (simulation time = experiment time + shift) and the mean relative
/// error of Z after it, over experimental points with T in (0.3, t_max].
fn aligned_error(sim: &[(f64, f64)], exp: &[(f64, f64)], t_max: f64) -> (f64, f64) {
    let points: Vec<&(f64, f64)> = exp.iter().filter(|p| p.0 > 0.3 && p.0 <= t_max).collect();
    let err = |shift: f64| points.iter().map(|p| (z_at(sim, p.0 + shift) - p.1).abs() / p.1).sum::<f64>() / points.len() as f64;
    let mut best = (0.0, err(0.0));
    for k in -60..=60 {
        let s = k as f64 * 0.01;
        let e = err(s);
        if e < best.1 {
            best = (s, e);
        }
    }
    best
}

/// Least-squares slope dZ/dT over T in [t0, t1].
fn slope(points: &[(f64, f64)], t0: f64, t1: f64) -> f64 {
    Fit::of(points.iter().copied().filter(|p| p.0 >= t0 && p.0 <= t1)).slope()
}

#[test]
fn surge_front_follows_martin_moyce_and_koshizuka() {
    let (Some(mm), Some(kz)) = (read_csv("martin_moyce_1952_a2.25in.csv"), read_csv("koshizuka_etal_1995.csv")) else {
        eprintln!("skipping: ../shared/validation is absent");
        return;
    };
    // From the lattice at zero pressure (the study's) and from the hydrostatic state, with the
    // study's walls; from the lattice with free-slip walls; and with the case file's defaults
    // (density diffusion and the packing correction).
    use initial::InitialState::{Hydrostatic, Lattice};
    for (initial, slip, defaults) in [
        (Lattice, WallSlip::Study, false),
        (Hydrostatic, WallSlip::Study, false),
        (Lattice, WallSlip::Free, false),
        (Lattice, WallSlip::Study, true),
    ] {
        // Martin and Moyce's column: a = 2.25 in; l0 = a / 20; a slab four particles thick.
        let (fronts, fluid0, fluid1) = run_dam_break(0.05715, 20, 4, 3.2, initial, slip, defaults);
        assert_eq!(fluid0, fluid1, "fluid particles were lost");
        // The gauge-based front probe follows the farthest particle while the surge is one body
        // (until the tip thins out into drops, late in the run).
        let lead =
            fronts.farthest.iter().zip(&fronts.gauged).filter(|(f, _)| f.0 <= 2.0).map(|(f, g)| (f.1 - g.1).abs()).fold(0.0, f64::max);
        eprintln!("front probe against the farthest particle, T <= 2: largest difference {lead:.3} a");
        assert!(lead < 0.1, "the gauged front differs from the farthest particle by {lead} a");
        let front = &fronts.gauged;
        // Tolerances: Martin and Moyce's two digitisations differ by about 2%, and Koshizuka's front
        // is slower late in the run than Martin and Moyce's (dZ/dT about 1.1 against 1.35 over
        // T = 1.2 to 3), so its speed is reported, not asserted.
        for (name, exp, tolerance, check_speed) in
            [("Martin and Moyce 1952 (a = 2.25 in)", &mm, 0.05, true), ("Koshizuka et al. 1995", &kz, 0.06, false)]
        {
            let (shift, err) = aligned_error(front, exp, 3.0);
            let unshifted = {
                let pts: Vec<&(f64, f64)> = exp.iter().filter(|p| p.0 > 0.3 && p.0 <= 3.0).collect();
                pts.iter().map(|p| (z_at(front, p.0) - p.1).abs() / p.1).sum::<f64>() / pts.len() as f64
            };
            let (s_sim, s_exp) = (slope(front, 1.5, 3.0), slope(exp, 1.5, 3.0));
            eprintln!(
                "{initial:?} start, {slip:?} walls{}, {name}: mean |Z error| {:.1}% unshifted, {:.1}% with simulation time shifted by {shift:+.2} in T; late front speed dZ/dT {s_sim:.3} against {s_exp:.3}",
                if defaults { ", the case file's defaults" } else { "" },
                100.0 * unshifted,
                100.0 * err
            );
            // METHOD.md 5a: the front leads by a near-constant time (the gate-release delay of the
            // experiment); after one shift the error falls to a few percent.
            assert!(err < tolerance, "{name}: mean error {err} after the shift");
            assert!(shift.abs() <= 0.5, "{name}: shift {shift}");
            if check_speed {
                assert!((s_sim - s_exp).abs() / s_exp < 0.1, "{name}: front speed {s_sim} against {s_exp}");
            }
        }
    }
}

/// A narrow 3D dam break (column 0.05 m x 0.1 m, four particles thick) at rest, for the
/// bitwise tests; with `body`, a block (density 1500) on the floor at the foot of the column, so the
/// rigid-body paths (extrapolated pressures, corrective gradient, contact) are covered too.
fn small_dam_break(body: bool) -> (Parameters, Particles, Vec<Motion>, Vec<RigidBody>) {
    let a = 0.05;
    let l0 = a / 10.0;
    let interior = Box3 { min: DVec3::ZERO, max: DVec3::new(3.0 * a, 4.0 * l0, 2.2 * a) };
    let spec = SceneSpec {
        spacing: l0,
        origin: DVec3::ZERO,
        tank: Some(TankSpec { interior, wall_layers: 2, dummy_layers: 2, periodic_y: false }),
        fluids: vec![Box3 { min: DVec3::ZERO, max: DVec3::new(a, 4.0 * l0, 2.0 * a) }],
        gates: vec![],
        solids: vec![],
        bodies: if body {
            let cells = (0..3).flat_map(|k| (1..3).flat_map(move |j| (3..6).map(move |i| [i, j, k]))).collect();
            vec![BodySpec {
                name: "block".into(),
                cells,
                density: 1500.0,
                mass_properties: None,
                friction: 0.6,
                velocity: DVec3::ZERO,
                angular_velocity: DVec3::ZERO,
            }]
        } else {
            vec![]
        },
    };
    let (particles, gates, bodies, _) = build_scene(&spec).unwrap();
    let margin = DVec3::splat(6.0 * l0);
    let params = Parameters::new(l0, (2.0 * 9.81 * 2.0 * a).sqrt(), interior.min - margin, interior.max + margin);
    (params, particles, gates, bodies)
}

fn same_bits(a: &Particles, b: &Particles) -> bool {
    let v = |x: &[DVec3], y: &[DVec3]| x.iter().zip(y).all(|(p, q)| p.to_array().map(f64::to_bits) == q.to_array().map(f64::to_bits));
    a.len() == b.len() && a.id == b.id && v(&a.pos, &b.pos) && v(&a.vel, &b.vel)
}

/// The AVX-512 and SSE2 neighbour filters give bitwise the same run (where the CPU has AVX-512;
/// elsewhere both runs use SSE2 and the test says so).
#[test]
fn wide_and_narrow_filters_give_the_same_bits() {
    // The study's method; density diffusion and the packing correction of the step's own mean;
    // the same with density diffusion's step in the gradient's pass; and the case file's
    // defaults (the correction's running average over 3 s).
    for (body, diffusion, packing, fused, packing_time) in [
        (false, 0.0, 0.0, false, 0.0),
        (true, 0.0, 0.0, false, 0.0),
        (true, 0.1, 0.0, false, 0.0),
        (true, 0.1, 0.08, false, 0.0),
        (true, 0.1, 0.08, true, 0.0),
        (true, 0.1, 0.08, false, 3.0),
    ] {
        wide_and_narrow_agree(body, diffusion, packing, fused, packing_time);
    }
}

fn wide_and_narrow_agree(body: bool, diffusion: f64, packing: f64, fused: bool, packing_time: f64) {
    // Each x86 filter forced in turn (those this CPU lacks fall back and are reported).
    let run = |filter: Filter| {
        let (mut params, particles, gates, bodies) = small_dam_break(body);
        params.density_diffusion = diffusion;
        params.packing_correction = packing;
        params.fused_diffusion = fused;
        params.packing_time = packing_time;
        let mut sim = Simulation::new(params, particles, gates, bodies).unwrap();
        let used = sim.set_filter(filter);
        for _ in 0..150 {
            sim.advance().unwrap();
        }
        (sim.state.particles, used)
    };
    let (narrow, used_narrow) = run(Filter::Sse2);
    assert_eq!(used_narrow, Filter::Sse2);
    for filter in [Filter::Avx2, Filter::Avx512] {
        let (wide, used) = run(filter);
        if used != filter {
            eprintln!("no {} on this CPU: the run used {}", filter.name(), used.name());
        }
        assert!(same_bits(&narrow, &wide), "{} against SSE2", used.name());
        assert!(narrow.pressure.iter().zip(&wide.pressure).all(|(a, b)| a.to_bits() == b.to_bits()));
        let averages = |p: &Particles| p.packing_average.iter().flatten().map(|c| c.to_bits()).collect::<Vec<_>>();
        assert_eq!(averages(&narrow), averages(&wide), "{} against SSE2: the packing averages", used.name());
        assert_eq!(narrow.packing_average.is_empty(), packing_time == 0.0);
        // The water has moved: the comparison is not between two states at rest.
        assert!(wide.vel.iter().any(|v| v.length() > 0.1));
    }
}

/// The grid is rebuilt only when particles may have left the skin, so the particle order depends
/// on when it last was: a run restarted from its particles and `grid_state` continues bitwise,
/// and one restarted without it (grid rebuilt at the restart) does not.
#[test]
fn a_restart_with_the_grid_state_continues_bitwise() {
    for body in [false, true] {
        restart_continues_bitwise(body);
    }
}

fn restart_continues_bitwise(body: bool) {
    let (params, particles, gates, bodies) = small_dam_break(body);
    let mut whole = Simulation::new(params, particles, gates.clone(), bodies).unwrap();
    // Restart late in the life of a grid (particles have crossed cells since it was built) but
    // not just before a rebuild (which would make both restarts the same).
    let skin = whole.params.skin * whole.params.spacing;
    while whole.state.step < 300 || !(whole.grid_state().drift > 0.5 * skin && whole.grid_state().drift < 0.8 * skin) {
        whole.advance().unwrap();
    }
    let saved = (whole.state.particles.clone(), whole.grid_state(), whole.state.step, whole.state.bodies.clone());
    assert!(saved.1.drift > 0.0, "the restart must fall between two grid rebuilds");
    for _ in 0..300 {
        whole.advance().unwrap();
    }
    let restart = |grid| {
        let mut sim = Simulation::resume(params, saved.0.clone(), gates.clone(), saved.3.clone(), grid).unwrap();
        sim.state.step = saved.2;
        for _ in 0..300 {
            sim.advance().unwrap();
        }
        sim.state.particles
    };
    assert!(same_bits(&restart(Some(saved.1.clone())), &whole.state.particles));
    assert!(!same_bits(&restart(None), &whole.state.particles), "the test cannot tell a restored grid from a rebuilt one");
}

/// One and two worker threads give bitwise the same run, with a rigid body in the water (the
/// extrapolated pressures, the corrective gradient and the contacts included).
#[test]
fn one_and_two_threads_give_the_same_bits_with_a_body() {
    let run = |threads: usize| {
        let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
        pool.install(|| {
            let (params, particles, gates, bodies) = small_dam_break(true);
            let mut sim = Simulation::new(params, particles, gates, bodies).unwrap();
            for _ in 0..150 {
                sim.advance().unwrap();
            }
            (sim.state.particles, sim.state.bodies)
        })
    };
    let (one, b1) = run(1);
    let (two, b2) = run(2);
    assert!(same_bits(&one, &two));
    assert_eq!(b1, b2);
    assert!(b2[0].fluid_force.length() > 0.0);
}
