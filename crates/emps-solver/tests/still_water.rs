//! Still water in a tank: hydrostatic pressure, rest, no leaks (METHOD.md sections 5a and 9).

mod common;

use common::Fit;
use emps_solver::*;
use glam::DVec3;

pub fn still_water(l0: f64, depth: f64, width: f64, gradient: GradientForm) -> Simulation {
    still_water_from(l0, depth, width, gradient, initial::InitialState::Lattice)
}

pub fn still_water_from(l0: f64, depth: f64, width: f64, gradient: GradientForm, start: initial::InitialState) -> Simulation {
    let interior = Box3 { min: DVec3::ZERO, max: DVec3::new(width, width, depth + 0.05) };
    let spec = SceneSpec {
        spacing: l0,
        origin: DVec3::ZERO,
        tank: Some(TankSpec { interior, wall_layers: 2, dummy_layers: 2, periodic_y: false }),
        fluids: vec![Box3 { min: DVec3::ZERO, max: DVec3::new(width, width, depth) }],
        gates: vec![],
        solids: vec![],
        bodies: vec![],
    };
    let (mut particles, gates, bodies, _) = build_scene(&spec).unwrap();
    let u_max = (2.0 * 9.81 * depth).sqrt();
    let margin = DVec3::splat(5.0 * l0);
    let mut params = Parameters::new(l0, u_max, interior.min - margin, interior.max + margin + DVec3::new(0.0, 0.0, depth));
    params.gradient = gradient;
    if start == initial::InitialState::Hydrostatic {
        initial::hydrostatic(&mut particles, spec.origin, &params).unwrap();
    }
    Simulation::new(params, particles, gates, bodies).unwrap()
}

/// Per depth bin of two layers below the free surface: (sum of P, sum of depth h, samples). The
/// free surface is the top of the highest layer of fluid particles (their centre plus l0 / 2).
fn accumulate_layers(sim: &Simulation, acc: &mut Vec<(f64, f64, usize)>) {
    let p = &sim.state.particles;
    let l0 = sim.params.spacing;
    let fluid: Vec<usize> = (0..p.len()).filter(|&i| p.kind[i] == Kind::Fluid).collect();
    let top = fluid.iter().map(|&i| p.pos[i].z).fold(f64::MIN, f64::max);
    for &i in &fluid {
        let k = ((top + 0.5 * l0 - p.pos[i].z) / (2.0 * l0)).floor() as usize;
        if acc.len() <= k {
            acc.resize(k + 1, (0.0, 0.0, 0));
        }
        acc[k].0 += p.pressure[i];
        acc[k].1 += top + 0.5 * l0 - p.pos[i].z;
        acc[k].2 += 1;
    }
}

/// Ratios P / (rho0 g h) of the time- and bin-averaged pressure, bins below the top `skip`.
fn hydrostatic_ratios(acc: &[(f64, f64, usize)], rho_g: f64, skip: usize) -> Vec<f64> {
    acc.iter().skip(skip).filter(|s| s.2 > 0).map(|s| s.0 / (rho_g * s.1)).collect()
}

/// Slope of the time-averaged pressure against height, from 3 cm above the floor to 3 cm below
/// the surface, in units of rho0 g; `pressure`, `height`, `samples` are sums by layer of l0.
fn pressure_slope(sim: &Simulation, pressure: &[f64], height: &[f64], samples: &[usize]) -> (f64, usize) {
    let p = &sim.state.particles;
    let top = (0..p.len()).filter(|&i| p.kind[i] == Kind::Fluid).map(|i| p.pos[i].z).fold(f64::MIN, f64::max);
    let points: Vec<(f64, f64)> = (0..samples.len())
        .filter(|&k| samples[k] > 0)
        .map(|k| (height[k] / samples[k] as f64, pressure[k] / samples[k] as f64))
        .filter(|&(z, _)| z > 0.03 && z < top - 0.03)
        .collect();
    (-Fit::of(points.iter().copied()).slope() / (1000.0 * 9.81), points.len())
}

/// A column of still water 0.2 m deep from the lattice start, with each gradient form: 1.5 s
/// to settle, then 0.5 s of pressures averaged by depth.
///
/// - The corrected gradient (the default) settles every two-layer bin within 5 % of rho0 g h; the
///   study's normalisation pushes harder, so its pressures settle lower.
/// - The plain symmetric gradient reads the water's density gradient under its own weight as a
///   pressure gradient (`2 P grad n / n`), so the corrected form's pressures rise more slowly
///   than the hydrostatic slope; [`GradientForm::Consistent`] weights each pressure by the
///   particle's volume squared and settles at rho g (rho0 g plus the model water's compression,
///   under 1 % here). Slopes from the second half of the settling time.
/// - The water stays at rest, in the tank, with every particle.
///
/// (One test for the three forms: the corrected form's run serves both comparisons.)
#[test]
fn still_water_settles_to_hydrostatic_pressure() {
    let (l0, depth) = (0.01, 0.2);
    let (mut means, mut slopes) = (Vec::new(), Vec::new());
    for form in [GradientForm::Corrected, GradientForm::Study, GradientForm::Consistent] {
        let mut sim = still_water(l0, depth, 0.1, form);
        let fluid0 = sim.state.particles.counts()[0];
        let settle = (1.5 / sim.params.dt).round() as u64;
        let (mut pressure, mut height, mut samples) = (vec![0.0; 40], vec![0.0; 40], vec![0usize; 40]);
        for s in 0..settle {
            sim.advance().unwrap();
            if s * 2 < settle {
                continue;
            }
            let p = &sim.state.particles;
            for i in (0..p.len()).filter(|&i| p.kind[i] == Kind::Fluid) {
                let k = (p.pos[i].z / l0).floor() as usize;
                if k < 40 {
                    pressure[k] += p.pressure[i];
                    height[k] += p.pos[i].z;
                    samples[k] += 1;
                }
            }
        }
        let (slope, layers) = pressure_slope(&sim, &pressure, &height, &samples);
        eprintln!("{form:?}: dP/dz over {layers} layers = {slope:.4} rho0 g");
        slopes.push(slope);
        if form == GradientForm::Consistent {
            continue;
        }
        // Average over the next 0.5 s.
        let mut acc = Vec::new();
        let mut rms_max: f64 = 0.0;
        for _ in 0..50 {
            for _ in 0..((0.01 / sim.params.dt).round() as u64) {
                sim.advance().unwrap();
            }
            accumulate_layers(&sim, &mut acc);
            let p = &sim.state.particles;
            let v2: Vec<f64> = (0..p.len()).filter(|&i| p.kind[i] == Kind::Fluid).map(|i| p.vel[i].length_squared()).collect();
            rms_max = rms_max.max((v2.iter().sum::<f64>() / v2.len() as f64).sqrt());
        }
        let ratios = hydrostatic_ratios(&acc, 1000.0 * 9.81, 2);
        let mean = ratios.iter().sum::<f64>() / ratios.len() as f64;
        let worst = ratios.iter().map(|r| (r - 1.0).abs()).fold(0.0, f64::max);
        eprintln!(
            "{form:?}: P / rho0 g h by 2-layer bin (below the top 4 layers) {:?}; mean {mean:.4}, rms speed up to {rms_max:.4} m/s",
            ratios.iter().map(|r| (r * 1000.0).round() / 1000.0).collect::<Vec<_>>()
        );
        means.push(mean);
        if form == GradientForm::Corrected {
            assert!(worst < 0.05, "corrected gradient: a depth bin is {:.1}% off rho0 g h", 100.0 * worst);
        }
        // At rest: the rms speed stays a small fraction of sqrt(g H).
        let scale = (9.81 * depth).sqrt();
        assert!(rms_max < 0.03 * scale, "still water moves: rms {rms_max} m/s against sqrt(g H) = {scale}");
        // No particle left, none went through a wall.
        assert_eq!(sim.state.particles.counts()[0], fluid0);
        assert_eq!(sim.state.removed, [0; 4]);
        let p = &sim.state.particles;
        assert!((0..p.len()).filter(|&i| p.kind[i] == Kind::Fluid).all(|i| {
            let x = p.pos[i];
            x.x > 0.0 && x.y > 0.0 && x.z > 0.0 && x.x < 0.1 && x.y < 0.1
        }));
    }
    // The study's normalisation pushes harder than the corrected one: its pressure settles lower.
    assert!(means[1] < means[0], "study {} vs corrected {}", means[1], means[0]);
    assert!(slopes[0] < 0.985, "the corrected form's slope {} (it settles below rho0 g)", slopes[0]);
    assert!((0.995..1.025).contains(&slopes[2]), "the consistent form's slope {}", slopes[2]);
}

/// The gauge's water level on a sloping surface and under a splash (no stepping: the particles
/// are placed, then measured).
#[test]
fn gauge_reads_a_sloping_surface_and_ignores_a_splash() {
    let l0 = 0.01;
    let mut p = Particles::default();
    // Floor: two layers of wall particles under x, y in [0, 0.2] x [0, 0.06].
    for k in 0..2 {
        for j in 0..6 {
            for i in 0..20 {
                p.push(DVec3::new((i as f64 + 0.5) * l0, (j as f64 + 0.5) * l0, -(k as f64 + 0.5) * l0), Kind::Wall, 0);
            }
        }
    }
    // Water whose surface rises from 0.05 m at x = 0 to 0.15 m at x = 0.2 (a column of whole
    // layers under 0.05 + 0.5 x), and a splash 5 layers above the column at x = 0.155.
    let surface = |x: f64| 0.05 + 0.5 * x;
    for i in 0..20 {
        let x = (i as f64 + 0.5) * l0;
        let layers = (surface(x) / l0).floor() as usize;
        for j in 0..6 {
            for k in 0..layers {
                p.push(DVec3::new(x, (j as f64 + 0.5) * l0, (k as f64 + 0.5) * l0), Kind::Fluid, 0);
            }
        }
        if i == 15 {
            for j in 0..6 {
                p.push(DVec3::new(x, (j as f64 + 0.5) * l0, (layers as f64 + 5.5) * l0), Kind::Fluid, 0);
            }
        }
    }
    let params = Parameters::new(l0, 1.0, DVec3::new(-0.05, -0.05, -0.05), DVec3::new(0.25, 0.11, 0.3));
    let sim = Simulation::new(params, p, vec![], vec![]).unwrap();
    for x in [0.025, 0.085, 0.155, 0.195] {
        let level = instruments::water_level(&sim, x, 0.035, 1.5 * l0, 0.0);
        // The highest column within the radius (1.5 l0: the columns beside it too).
        let expected = [-l0, 0.0, l0]
            .iter()
            .map(|dx| x + dx)
            .filter(|c| *c > 0.0 && *c < 0.2)
            .map(|c| (surface(c) / l0).floor() * l0)
            .fold(0.0, f64::max);
        eprintln!("x = {x}: level {:.4} m, depth {:.4}, expected {expected:.4}", level.surface, level.depth());
        assert!((level.surface - expected).abs() < 0.5 * l0, "x = {x}: {level:?}");
        assert!(level.bed.abs() < 1e-12, "{level:?}");
    }
    // Off the water: dry, the bed's height.
    let dry = instruments::water_level(&sim, 0.5, 0.035, 1.5 * l0, 0.0);
    assert_eq!(dry.depth(), 0.0);
}

/// The hydrostatic initial state starts still water without the acoustic bang of the lattice
/// start: from the first step the water below the top layers reads rho0 g h within 3 %, and the
/// largest kinetic energy of the first 0.2 s (two acoustic periods 4 h / c of the column) is
/// well below the lattice start's. (After that both settle into the same small jitter of the
/// method, see docs/validation.md.)
#[test]
fn a_hydrostatic_start_begins_at_rest() {
    let (l0, depth) = (0.01, 0.2);
    let mut peak = Vec::new();
    for start in [initial::InitialState::Lattice, initial::InitialState::Hydrostatic] {
        let mut sim = still_water_from(l0, depth, 0.1, GradientForm::Corrected, start);
        sim.advance().unwrap();
        let mut acc = Vec::new();
        accumulate_layers(&sim, &mut acc);
        let first = hydrostatic_ratios(&acc, 1000.0 * 9.81, 2);
        let mut most: f64 = 0.0;
        while sim.time() < 0.2 {
            sim.advance().unwrap();
            most = most.max(sim.diagnostics().kinetic_energy);
        }
        eprintln!("{start:?} start: P / rho0 g h after one step {first:.3?}, largest kinetic energy to t = 0.2 s {most:.2e} J");
        if start == initial::InitialState::Hydrostatic {
            assert!(first.iter().all(|r| (r - 1.0).abs() < 0.03), "{first:?}");
        } else {
            assert!(first.iter().all(|r| *r < 0.5), "the lattice starts near zero pressure: {first:?}");
        }
        peak.push(most);
    }
    assert!(peak[1] < 0.75 * peak[0], "kinetic energy {peak:?}");
}

/// The hydrostatic squeeze is the same bits on one and on two threads.
#[test]
fn the_hydrostatic_squeeze_does_not_depend_on_the_thread_count() {
    let squeezed = |threads: usize| {
        let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
        pool.install(|| {
            still_water_from(0.01, 0.1, 0.1, GradientForm::Corrected, initial::InitialState::Hydrostatic).state.particles.pos.clone()
        })
    };
    let (one, two) = (squeezed(1), squeezed(2));
    assert!(one.iter().zip(&two).all(|(a, b)| a.to_array().map(f64::to_bits) == b.to_array().map(f64::to_bits)));
}

/// Density diffusion (`density_diffusion`, delta-SPH's remedy for the explicit method's
/// pressure noise) in still water: the bulk's pressure stays hydrostatic under the gauge's
/// level, the level stays where it is without it (the diffusion moves no water), and the
/// particles' pressures scatter about the hydrostatic line much less.
#[test]
fn density_diffusion_keeps_still_water_hydrostatic_and_quiets_its_pressure() {
    let (l0, depth, width) = (0.01, 0.15, 0.1);
    let run = |delta: f64| {
        let mut sim = still_water_from(l0, depth, width, GradientForm::Corrected, initial::InitialState::Hydrostatic);
        sim.params.density_diffusion = delta;
        let rho_g = sim.params.density * 9.81;
        let (mut levels, mut scatter, mut pressure, mut hydrostatic, mut samples) = (Vec::new(), 0.0, 0.0, 0.0, 0usize);
        while sim.time() < 0.6 {
            sim.advance().unwrap();
            if sim.time() > 0.2 && sim.state.step.is_multiple_of(10) {
                let level = instruments::water_level(&sim, 0.5 * width, 0.5 * width, l0, 0.0).surface;
                levels.push(level);
                let p = &sim.state.particles;
                for i in 0..p.len() {
                    // Below the top two layers: the bulk, where P should be rho0 g (level - z).
                    if p.kind[i] == Kind::Fluid && p.pos[i].z < level - 2.0 * l0 {
                        let expected = rho_g * (level - p.pos[i].z);
                        scatter += (p.pressure[i] - expected).powi(2);
                        pressure += p.pressure[i];
                        hydrostatic += expected;
                        samples += 1;
                    }
                }
            }
        }
        let level = levels.iter().sum::<f64>() / levels.len() as f64;
        (pressure / hydrostatic, level, (scatter / samples as f64).sqrt() / (rho_g * depth))
    };
    let (plain_ratio, plain_level, plain_scatter) = run(0.0);
    let (ratio, level, scatter) = run(0.1);
    eprintln!(
        "bulk pressure / rho0 g (level - z), gauge level, rms scatter about it / rho0 g h: \
         without {plain_ratio:.4}, {plain_level:.4} m, {plain_scatter:.4}; with delta 0.1 {ratio:.4}, {level:.4} m, {scatter:.4}"
    );
    // Within issue 8's 3 % at 10 mm (it reads 0.973, against 0.981 without).
    assert!((ratio - 1.0).abs() < 0.03, "{ratio}");
    assert!((level - plain_level).abs() < 0.25 * l0, "{level} against {plain_level}");
    assert!(scatter < 0.5 * plain_scatter, "{scatter} against {plain_scatter}");
}
