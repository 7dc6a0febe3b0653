//! A standing wave in a closed tank, periodic across its width: linear theory keeps its height
//! (water's viscosity takes under 0.1 % of a 0.4 m wave over a few periods, and the free-slip
//! walls have no boundary layer), so the height it loses measures the method's own dissipation,
//! the loss behind the wave flume's falling heights (docs/waves.md).
//!
//! The tank is one wavelength long (the second sloshing mode); the water starts in its
//! hydrostatic state with a flat surface and the velocity field of linear theory at the instant
//! the surface passes through still level, `u = grad phi`,
//! `phi = (a omega / k) cosh(k z) / sinh(k d) cos(k x)`.

use emps_solver::*;
use glam::DVec3;

struct Wave {
    l0: f64,
    /// Amplitude a (m); the wave height is 2 a.
    amplitude: f64,
    depth: f64,
    length: f64,
    /// The wave runs along the periodic y axis (no end walls) instead of along x.
    along_y: bool,
    /// The tank's width across the wave, in spacings (at least three search reaches).
    width_cells: f64,
    wall_layers: usize,
}

impl Wave {
    fn k(&self) -> f64 {
        2.0 * std::f64::consts::PI / self.length
    }
    fn omega(&self) -> f64 {
        (9.81 * self.k() * (self.k() * self.depth).tanh()).sqrt()
    }
    fn period(&self) -> f64 {
        2.0 * std::f64::consts::PI / self.omega()
    }
    /// Mechanical energy of linear theory (J) in a tank `width` wide.
    fn energy(&self, width: f64) -> f64 {
        0.25 * 1000.0 * 9.81 * self.amplitude * self.amplitude * self.length * width
    }
}

fn env(name: &str) -> Option<f64> {
    std::env::var(name).ok().map(|v| v.parse().unwrap_or_else(|_| panic!("{name}={v}: not a number")))
}

/// The wave's simulation, with `tune` applied to the parameters before the particles are squeezed.
fn standing_wave(w: &Wave, hydrostatic: bool, tune: impl FnOnce(&mut Parameters)) -> Simulation {
    let l0 = w.l0;
    let width = w.width_cells * l0;
    let (lx, ly) = if w.along_y { (width, w.length) } else { (w.length, width) };
    let interior = Box3 { min: DVec3::ZERO, max: DVec3::new(lx, ly, w.depth + 0.05) };
    let spec = SceneSpec {
        spacing: l0,
        origin: DVec3::ZERO,
        tank: Some(TankSpec { interior, wall_layers: w.wall_layers, dummy_layers: 2, periodic_y: true }),
        fluids: vec![Box3 { min: DVec3::ZERO, max: DVec3::new(lx, ly, w.depth) }],
        gates: vec![],
        solids: vec![],
        bodies: vec![],
    };
    let (mut particles, gates, bodies, _) = build_scene(&spec).unwrap();
    let margin = DVec3::new(0.05, 0.0, 0.05);
    let mut params = Parameters::new(l0, (2.0 * 9.81 * w.depth).sqrt(), interior.min - margin, interior.max + margin);
    params.periodic_y = true;
    params.wall_slip = WallSlip::Free;
    params.dt = params.auto_dt();
    tune(&mut params);
    if hydrostatic {
        initial::hydrostatic(&mut particles, DVec3::ZERO, &params).unwrap();
    }
    Simulation::new(params, particles, gates, bodies).unwrap()
}

/// Gives the fluid linear theory's velocity field at the particles' current places.
fn start_wave(w: &Wave, sim: &mut Simulation) {
    let (k, om) = (w.k(), w.omega());
    let s = (k * w.depth).sinh();
    let particles = &mut sim.state.particles;
    for i in 0..particles.len() {
        if particles.kind[i] == Kind::Fluid {
            let x = particles.pos[i];
            let z = x.z.clamp(0.0, w.depth);
            let xs = if w.along_y { x.y } else { x.x };
            let u = -w.amplitude * om * (k * z).cosh() / s * (k * xs).sin();
            let uz = w.amplitude * om * (k * z).sinh() / s * (k * xs).cos();
            particles.vel[i] = if w.along_y { DVec3::new(0.0, u, uz) } else { DVec3::new(u, 0.0, uz) };
        }
    }
}

/// What a run measured.
struct Decay {
    /// The mode's amplitude (1 at the start) at its largest in each half period around
    /// t = n T / 2, n = 0, 1, ...
    peaks: Vec<f64>,
    /// The surface's largest excursion at the antinodes in each half period from t = n T / 2,
    /// over the amplitude a.
    surface: Vec<f64>,
    /// The fluid's kinetic energy at the start over linear theory's wave energy.
    start_energy: f64,
}

impl Decay {
    /// The share of its amplitude the wave keeps per period, geometric mean over the run.
    fn kept_per_period(&self) -> f64 {
        let n = self.peaks.len() - 1;
        (self.peaks[n] / self.peaks[0]).powf(2.0 / n as f64)
    }
}

/// Runs the wave of `w` for `periods` periods after `prerun` seconds of still water; `wave_tune`
/// changes the parameters when the wave starts (after the prerun).
fn measure(w: &Wave, sim: &mut Simulation, prerun: f64, periods: f64, wave_tune: impl FnOnce(&mut Parameters), trace: bool) -> Decay {
    while sim.time() < prerun {
        sim.advance().unwrap();
    }
    wave_tune(&mut sim.params);
    let t0 = sim.time();
    let quiet = sim.diagnostics().kinetic_energy;
    start_wave(w, sim);
    let d0 = sim.diagnostics();
    let e0 = d0.kinetic_energy;
    let width = w.width_cells * w.l0;
    if trace {
        eprintln!(
            "l0 {} a {} T {:.4} s, c {:.3} m/s, dt {:.3e} s; kinetic energy before the wave {quiet:.3e} J, with it {e0:.5e} J, theory {:.5e} J",
            w.l0,
            w.amplitude,
            w.period(),
            sim.params.sound_speed,
            sim.params.dt,
            w.energy(width)
        );
    }
    let t_end = t0 + periods * w.period();
    // The mode's amplitude: the fluid's velocities projected on linear theory's field of the
    // wave at its start, at the particles' current places (settling, sound and jostle project
    // to almost nothing over a whole wavelength).
    let (k, s) = (w.k(), (w.k() * w.depth).sinh());
    let mode = |sim: &Simulation| {
        let p = &sim.state.particles;
        let (mut num, mut den) = (0.0, 0.0);
        for i in 0..p.len() {
            if p.kind[i] == Kind::Fluid {
                let x = p.pos[i];
                let z = x.z.clamp(0.0, w.depth);
                let xs = if w.along_y { x.y } else { x.x };
                let (u, uz) = (-(k * z).cosh() * (k * xs).sin(), (k * z).sinh() * (k * xs).cos());
                let f = if w.along_y { DVec3::new(0.0, u, uz) } else { DVec3::new(u, 0.0, uz) } / s * w.amplitude * w.omega();
                num += p.vel[i].dot(f);
                den += f.dot(f);
            }
        }
        num / den
    };
    // The surface at the three antinodes x = 0, L / 2 and L (l0 / 2 inside at the walls),
    // signed so that each moves like the one at x = 0: (sum of signed levels) / 3 moves by the
    // antinodes' elevation.
    let across = 0.5 * width + 0.5 * w.l0;
    let antinodes = [(0.5 * w.l0, 1.0), (0.5 * w.length, -1.0), (w.length - 0.5 * w.l0, 1.0)];
    let surface = |sim: &Simulation| {
        antinodes
            .iter()
            .map(|&(x, sign)| {
                let (x, y) = if w.along_y { (across, x) } else { (x, across) };
                sign * instruments::water_level(sim, x, y, w.l0, 0.0).surface
            })
            .sum::<f64>()
            / 3.0
    };
    let still = surface(sim);
    let q0 = mode(sim);
    let (mut peaks, mut best) = (Vec::new(), q0.abs());
    let (mut eta_peaks, mut eta_best) = (Vec::new(), 0.0f64);
    while sim.time() < t_end {
        sim.advance().unwrap();
        let half = (sim.time() - t0) / (0.5 * w.period());
        if (half + 0.5).floor() as usize > peaks.len() && sim.time() < t_end {
            peaks.push(best);
            best = 0.0;
        }
        // The surface peaks a quarter period after the velocity.
        if half.floor() as usize > eta_peaks.len() {
            eta_peaks.push(eta_best / w.amplitude);
            eta_best = 0.0;
        }
        eta_best = eta_best.max((surface(sim) - still).abs());
        best = best.max(mode(sim).abs());
    }
    let d = sim.diagnostics();
    if trace {
        eprintln!(
            "end: kinetic energy {:.3e} J ({:.4} of the start), potential {:.4e} J below the start's",
            d.kinetic_energy,
            d.kinetic_energy / e0,
            d0.potential_energy - d.potential_energy
        );
    }
    Decay { peaks: peaks.iter().map(|q| q / q0).collect(), surface: eta_peaks, start_energy: e0 / w.energy(width) }
}

/// The opt-in benches' knobs from the environment (see [`standing_wave_energy`]).
fn tune_from_env(p: &mut Parameters) {
    if let Some(e) = env("RESTITUTION") {
        p.restitution = e;
    }
    if let Some(d) = env("COLLISION") {
        p.collision_distance = d;
    }
    if let Some(f) = env("MACH_FACTOR") {
        p.sound_speed *= f;
        p.dt = p.auto_dt();
    }
    if let Some(f) = env("DT_FACTOR") {
        p.dt *= f;
    }
    if let Some(nu) = env("NU") {
        p.viscosity = nu;
    }
    if let Some(re) = env("RE") {
        p.effective_radius = re;
    }
    if let Some(dd) = env("DELTA") {
        p.density_diffusion = dd;
    }
    if let Some(c) = env("PACKING") {
        p.packing_correction = c;
    }
    if let Some(t) = env("PACKING_TIME") {
        p.packing_time = t;
    }
    if let Some(a) = env("AV") {
        p.artificial_viscosity = a;
    }
    match std::env::var("GRADIENT").as_deref() {
        Ok("study") => p.gradient = GradientForm::Study,
        Ok("consistent") => p.gradient = GradientForm::Consistent,
        _ => {}
    }
    if std::env::var("WALLP").as_deref() == Ok("density") {
        p.wall_pressure = WallPressure::Density;
    }
    if std::env::var("SLIP").as_deref() == Ok("study") {
        p.wall_slip = WallSlip::Study;
    }
    if let Some(f) = env("G_FACTOR") {
        p.gravity *= f;
    }
}

/// The method's loss, measured over a few periods: opt-in, every knob from the environment:
/// `L0` (m, default 0.005), `AMP` (m, 0.01), `DEPTH` (0.1), `LENGTH` (0.4), `PERIODS` (4),
/// `ALONG_Y=1` (the wave along the periodic axis: no end walls), `WIDTH` (spacings, 8),
/// `WALL_LAYERS` (2), `LATTICE=1` (lattice start instead of hydrostatic), `PRERUN=S` (S seconds
/// of still water first), `RESTITUTION`, `COLLISION` (x l0), `MACH_FACTOR` (c x f), `DT_FACTOR`,
/// `NU`, `RE` (x l0), `G_FACTOR` (gravity x f), `AV` (artificial viscosity; `WAVE_AV` sets it anew when the wave starts),
/// `DELTA` (density diffusion), `PACKING` (the packing correction's cut-off), `PACKING_TIME` (its
/// running average's time constant, s),
/// `GRADIENT=study|consistent`, `WALLP=density`, `SLIP=study` (default free slip). For example
/// `L0=0.01 PERIODS=3 cargo test --release -p emps-solver --test standing_wave -- --ignored --nocapture`.
/// Results in docs/waves.md.
#[test]
#[ignore]
fn standing_wave_energy() {
    let w = Wave {
        l0: env("L0").unwrap_or(0.005),
        amplitude: env("AMP").unwrap_or(0.01),
        depth: env("DEPTH").unwrap_or(0.1),
        length: env("LENGTH").unwrap_or(0.4),
        along_y: std::env::var("ALONG_Y").is_ok(),
        width_cells: env("WIDTH").unwrap_or(8.0),
        wall_layers: env("WALL_LAYERS").unwrap_or(2.0) as usize,
    };
    let mut sim = standing_wave(&w, std::env::var("LATTICE").is_err(), tune_from_env);
    let wave_av = env("WAVE_AV");
    let decay = measure(
        &w,
        &mut sim,
        env("PRERUN").unwrap_or(0.0),
        env("PERIODS").unwrap_or(4.0),
        |p| {
            if let Some(a) = wave_av {
                p.artificial_viscosity = a;
            }
        },
        true,
    );
    eprintln!("kinetic energy at the start over linear theory's wave energy: {:.4}", decay.start_energy);
    for (n, q) in decay.peaks.iter().enumerate() {
        let per_period = if n >= 2 { q / decay.peaks[n - 2] } else { f64::NAN };
        eprintln!(
            "t/T {:.1}: mode amplitude {q:.4} ({per_period:.4} of a period before); the surface at the antinodes, half period from t/T {:.1}: {:.4} a",
            n as f64 / 2.0,
            n as f64 / 2.0,
            decay.surface.get(n).copied().unwrap_or(f64::NAN)
        );
    }
    eprintln!("kept per period, geometric mean: {:.4}", decay.kept_per_period());
}

/// The shipped wave set-up's loss (free-slip walls, hydrostatic start, default gradient and
/// walls), coarse and short so that it fits the default suite: the wave starts as linear theory
/// has it, and keeps what this version keeps. This is a guard, not the target: issue 9 wants
/// waves that keep their height, and this one keeps about 0.68 of it per period (docs/waves.md);
/// the study's rough walls keep 0.57 and the study's whole method 0.44 to 0.57, so a change
/// that brings back their loss fails here.
#[test]
fn a_standing_wave_starts_as_linear_theory_and_loses_no_more_than_this_version() {
    let w = Wave { l0: 0.01, amplitude: 0.01, depth: 0.1, length: 0.4, along_y: false, width_cells: 8.0, wall_layers: 2 };
    let mut sim = standing_wave(&w, true, |_| {});
    let decay = measure(&w, &mut sim, 0.0, 2.6, |_| {}, false);
    let kept = decay.kept_per_period();
    eprintln!(
        "start energy {:.4} of theory; mode peaks {:?}; surface peaks {:?}; kept per period {kept:.4}",
        decay.start_energy, decay.peaks, decay.surface
    );
    // The lattice's water carries linear theory's velocity field: its kinetic energy is the
    // wave's to the lattice's sampling of it, and the surface rises to a within a spacing.
    assert!((decay.start_energy - 1.0).abs() < 0.05, "start energy {:.4} of theory", decay.start_energy);
    assert!((decay.surface[0] - 1.0).abs() < 0.2, "first crest {:.3} a", decay.surface[0]);
    assert!(kept > 0.62, "the wave keeps {kept:.4} of its amplitude per period");
}

/// A horizontal vortex array that needs no free-surface motion: in a tank L long (free-slip end
/// walls at x = 0 and L) and W wide (periodic in y), water `DEPTH` deep moving as the stream
/// function `psi = (U / ky) sin(pi x / L) sin(ky y)`, ky = 2 pi / W, uniform in depth. It is an
/// exact solution of the Navier-Stokes equations with these walls, decaying as
/// `exp(-nu (kx^2 + ky^2) t)`; its pressure is `rho U^2`-small. The particles must move across
/// the lattice's planes (the strain turns at every angle), unlike the shear layers along them,
/// so its decay measures the bulk method's own dissipation of such a flow, away from the free
/// surface's dynamics. Opt-in: `L0` (0.01), `U` (0.05 m/s), `DEPTH` (0.05), `LENGTH` (0.4),
/// `TIME` (2 s), and the method's knobs of [`standing_wave_energy`] (`NU`, `DELTA`, `PACKING`,
/// `RE`, `G_FACTOR`, ...).
#[test]
#[ignore]
fn vortex_array_decay() {
    let l0 = env("L0").unwrap_or(0.01);
    let u0 = env("U").unwrap_or(0.05);
    let depth = env("DEPTH").unwrap_or(0.05);
    let length = env("LENGTH").unwrap_or(0.4);
    let width = length;
    let interior = Box3 { min: DVec3::ZERO, max: DVec3::new(length, width, depth + 0.03) };
    let spec = SceneSpec {
        spacing: l0,
        origin: DVec3::ZERO,
        tank: Some(TankSpec { interior, wall_layers: 2, dummy_layers: 2, periodic_y: true }),
        fluids: vec![Box3 { min: DVec3::ZERO, max: DVec3::new(length, width, depth) }],
        gates: vec![],
        solids: vec![],
        bodies: vec![],
    };
    let (mut particles, gates, bodies, _) = build_scene(&spec).unwrap();
    let margin = DVec3::new(0.05, 0.0, 0.05);
    let mut params = Parameters::new(l0, (2.0 * 9.81 * depth).sqrt().max(10.0 * u0), interior.min - margin, interior.max + margin);
    params.periodic_y = true;
    params.wall_slip = WallSlip::Free;
    params.dt = params.auto_dt();
    tune_from_env(&mut params);
    if std::env::var("LATTICE").is_err() {
        initial::hydrostatic(&mut particles, DVec3::ZERO, &params).unwrap();
    }
    let mut sim = Simulation::new(params, particles, gates, bodies).unwrap();
    // QUENCH=S: S seconds of relaxation first, every fluid velocity zeroed after each step
    // (QUENCH_FREE=1: not zeroed, S seconds of still water as it moves on its own).
    let quench = env("QUENCH").unwrap_or(0.0);
    let damp_free = std::env::var("QUENCH_FREE").is_ok();
    while sim.time() < quench {
        sim.advance().unwrap();
        let p = &mut sim.state.particles;
        // The velocity one step gave from rest: dt times the residual acceleration.
        let (mut s2, mut cnt, mut mx) = (0.0, 0.0, 0.0f64);
        for i in 0..p.len() {
            if p.kind[i] == Kind::Fluid {
                s2 += p.vel[i].length_squared();
                cnt += 1.0;
                mx = mx.max(p.vel[i].length());
                if !damp_free {
                    p.vel[i] = DVec3::ZERO;
                }
            }
        }
        if sim.state.step.is_multiple_of(250) {
            eprintln!("quench t {:.3}: rms dt a {:.3e} m/s, largest {:.3e}", sim.time(), (s2 / cnt).sqrt(), mx);
        }
    }
    let t_start = sim.time();
    let (kx, ky) = (std::f64::consts::PI / length, 2.0 * std::f64::consts::PI / width);
    let field = |x: DVec3| DVec3::new(u0 * (kx * x.x).sin() * (ky * x.y).cos(), -u0 * kx / ky * (kx * x.x).cos() * (ky * x.y).sin(), 0.0);
    {
        let p = &mut sim.state.particles;
        for i in 0..p.len() {
            if p.kind[i] == Kind::Fluid {
                p.vel[i] = field(p.pos[i]);
            }
        }
    }
    let mode = |sim: &Simulation| {
        let p = &sim.state.particles;
        let (mut num, mut den, mut ke, mut count) = (0.0, 0.0, 0.0, 0.0);
        for i in 0..p.len() {
            if p.kind[i] == Kind::Fluid {
                let f = field(p.pos[i]);
                num += p.vel[i].dot(f);
                den += f.dot(f);
                ke += p.vel[i].length_squared();
                count += 1.0;
            }
        }
        (num / den, (ke / count).sqrt())
    };
    let nu = sim.params.viscosity;
    let rate = nu * (kx * kx + ky * ky);
    let time = env("TIME").unwrap_or(2.0);
    eprintln!("l0 {l0} U {u0} c {:.3} dt {:.3e}; theory decays as exp(-{rate:.3e} t)", sim.params.sound_speed, sim.params.dt);
    let mut next = 0.0;
    while sim.time() - t_start < time {
        if sim.time() - t_start >= next {
            let (a, ke) = mode(&sim);
            let t = sim.time() - t_start;
            if std::env::var("COARSE").is_ok() {
                let p = &sim.state.particles;
                for cell in [0.02, 0.04, 0.08] {
                    let nx = (length / cell).ceil() as usize;
                    let nz = (depth / cell).ceil().max(1.0) as usize;
                    let cell_of = |x: DVec3| {
                        let c = |v: f64, n: usize| ((v / cell).floor().max(0.0) as usize).min(n - 1);
                        c(x.x, nx) + nx * (c(x.y.rem_euclid(width), nx) + nx * c(x.z, nz))
                    };
                    let fluid: Vec<usize> = (0..p.len()).filter(|&i| p.kind[i] == Kind::Fluid).collect();
                    let mut sums = vec![(DVec3::ZERO, 0.0f64); nx * nx * nz];
                    for &i in &fluid {
                        let k = cell_of(p.pos[i]);
                        sums[k].0 += p.vel[i];
                        sums[k].1 += 1.0;
                    }
                    let e: f64 = fluid
                        .iter()
                        .map(|&i| {
                            let (v, m) = sums[cell_of(p.pos[i])];
                            (v / m).length_squared()
                        })
                        .sum();
                    let n = fluid.len() as f64;
                    eprintln!("   rms of the mean velocity over cells of {cell} m: {:.4} m/s", (e / n).sqrt());
                }
            }
            let dg = sim.diagnostics();
            eprintln!("   fluid kinetic energy {:.4e} J, potential {:.6e} J", dg.kinetic_energy, dg.potential_energy);
            let nu_eff = if t > 0.0 { -a.ln() / ((kx * kx + ky * ky) * t) } else { f64::NAN };
            eprintln!(
                "t {t:.3}: mode amplitude {a:.4} (theory {:.4}), rms speed {ke:.4} m/s, effective nu {nu_eff:.3e}",
                (-rate * t).exp()
            );
            next += 0.1;
        }
        sim.advance().unwrap();
    }
}
