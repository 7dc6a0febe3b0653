//! `emps bench`: particle-steps per second of the solver on the standard 3D dam break.

use std::time::Instant;

use anyhow::Result;
use clap::Args;
use emps_solver::{build_scene, Box3, Kind, Parameters, SceneSpec, SetupError, Simulation, TankSpec};
use glam::DVec3;

#[derive(Args)]
pub struct BenchArgs {
    /// Steps to time (after 20 warm-up steps).
    #[arg(long, default_value_t = 200)]
    steps: u64,
    /// Particle spacing l0 (m).
    #[arg(long, default_value_t = 0.005)]
    spacing: f64,
    /// Worker threads (default: all cores).
    #[arg(long)]
    threads: Option<usize>,
    /// Print the result as JSON.
    #[arg(long)]
    json: bool,
    /// Also sample this many point instruments every step (30 % gauges, 40 % pressure sensors on
    /// the floor and the wall behind the column, 30 % probes), writing their files to a temporary
    /// folder, and time them apart from the step.
    #[arg(long, default_value_t = 0)]
    instruments: usize,
    /// Also sample this many loads on the tank's faces every step (floor, x_min, x_max, y_min,
    /// y_max in turn), timed with the instruments.
    #[arg(long, default_value_t = 0)]
    loads: usize,
    /// The neighbour filter: sse2, avx2 or avx512 (default: the best this CPU has; one it
    /// lacks falls back to the best below it). Results are bitwise the same with each.
    #[arg(long)]
    filter: Option<String>,
    /// Split the case over this many ranks run as threads of this process (as `mpirun -n N`
    /// does with the `mpi` build); reports each rank's exchange traffic and time.
    #[arg(long)]
    ranks: Option<usize>,
    /// Density diffusion delta (the case file's `density_diffusion`, 0 to 1; default 0.1, as
    /// the case file's; 0 times the study's summed density).
    #[arg(long, default_value_t = emps_solver::params::DEFAULT_DENSITY_DIFFUSION)]
    density_diffusion: f64,
    /// The packing correction's surface cut-off (the case file's `packing_correction`, 0 to 1;
    /// default 0.08, as the case file's; 0 times the gradient without it).
    #[arg(long, default_value_t = emps_solver::params::DEFAULT_PACKING_CORRECTION)]
    packing_correction: f64,
    /// The time constant of the packing correction's running average, in seconds (the case
    /// file's `packing_time`; default 3, as the case file's; 0 takes out the step's own mean).
    #[arg(long, default_value_t = emps_solver::params::DEFAULT_PACKING_TIME)]
    packing_time: f64,
    /// Density diffusion's step in the pressure gradient's pass (the case file's
    /// `fused_diffusion = true`).
    #[arg(long)]
    fused_diffusion: bool,
}

/// `count` point instruments spread over the benchmark's water and `loads` loads (see
/// `BenchArgs::instruments`).
fn bench_instruments(count: usize, loads: usize, l0: f64) -> Vec<emps_io::instruments::Instrument> {
    use emps_io::instruments::{Face, Instrument, Measure, Mount, Part};
    let interior = Box3 { min: DVec3::ZERO, max: DVec3::new(0.5, 0.3, 0.22) };
    let re = 2.1 * l0;
    let faces = [Face::Floor, Face::XMin, Face::XMax, Face::YMin, Face::YMax];
    let faces = (0..loads).map(|k| Instrument {
        name: format!("load{k}"),
        measure: Measure::WallLoad { part: Part::Face(faces[k % 5], interior), about: DVec3::ZERO },
        every: 1,
    });
    (0..count)
        .map(|k| {
            // A point over the column's footprint, spread by a low-discrepancy sequence.
            let (u, v) = ((k as f64 * 0.618034) % 1.0, (k as f64 * 0.754878) % 1.0);
            let (x, y) = (0.005 + 0.09 * u, 0.005 + 0.29 * v);
            let measure = match k % 10 {
                0..=2 => Measure::Gauge { x, y, radius: 1.5 * l0, floor: 0.0 },
                3..=4 => Measure::Sensor { mount: Mount::Fixed(DVec3::new(x, y, 0.0)), radius: re, footprint: None, window: 0 },
                5..=6 => Measure::Sensor { mount: Mount::Fixed(DVec3::new(0.0, y, 0.2 * u)), radius: re, footprint: None, window: 0 },
                _ => Measure::Probe { position: DVec3::new(x, y, 0.1), radius: re },
            };
            Instrument { name: format!("i{k}"), measure, every: 1 }
        })
        .chain(faces)
        .collect()
}

/// The benchmark case: a water column 0.1 m long (x), 0.3 m across (y), 0.2 m high, at one end of
/// a tank five columns long (0.5 x 0.3 x 0.22 m inside), 2 wall + 2 dummy layers, released at t = 0;
/// `density_diffusion`, `packing_correction`, `packing_time` and `fused_diffusion` as `a` has them
/// (as in the case file; 0: none).
fn dam_break(a: &BenchArgs) -> Result<Simulation> {
    let l0 = a.spacing;
    let interior = Box3 { min: DVec3::ZERO, max: DVec3::new(0.5, 0.3, 0.22) };
    let spec = SceneSpec {
        spacing: l0,
        origin: DVec3::ZERO,
        tank: Some(TankSpec { interior, wall_layers: 2, dummy_layers: 2, periodic_y: false }),
        fluids: vec![Box3 { min: DVec3::ZERO, max: DVec3::new(0.1, 0.3, 0.2) }],
        gates: vec![],
        solids: vec![],
        bodies: vec![],
    };
    let (particles, gates, bodies, _) = build_scene(&spec)?;
    let u_max = (2.0 * 9.81 * 0.2f64).sqrt();
    let margin = DVec3::splat(6.0 * l0);
    let mut params = Parameters::new(l0, u_max, interior.min - margin, interior.max + margin + DVec3::new(0.0, 0.0, 0.2));
    params.density_diffusion = a.density_diffusion;
    params.packing_correction = a.packing_correction;
    params.packing_time = a.packing_time;
    params.fused_diffusion = a.fused_diffusion;
    // The case file's own checks (range, explicit stability), which `Simulation::new` makes:
    // of the bench's parameters only these flags can fail them.
    Simulation::new(params, particles, gates, bodies).map_err(|e| match e {
        SetupError::Parameters(e) => anyhow::anyhow!("--{}: {e}", e.name().replace('_', "-")),
        e => e.into(),
    })
}

pub fn run(a: BenchArgs) -> Result<()> {
    if let Some(t) = a.threads {
        rayon::ThreadPoolBuilder::new().num_threads(t).build_global()?;
    }
    #[cfg(feature = "mpi")]
    if let Some(comm) = crate::ranks::mpi_world() {
        return crate::ranks::run_mpi(comm, |c| split(&a, c));
    }
    match a.ranks {
        Some(0) => anyhow::bail!("--ranks must be at least 1"),
        Some(n) if n > 1 => return crate::ranks::run_threads(n, |c| split(&a, c)),
        _ => {}
    }
    let mut sim = dam_break(&a)?;
    set_filter(&mut sim, &a)?;
    for _ in 0..20 {
        sim.advance()?;
    }
    sim.timers = Default::default();
    (sim.sorts, sim.extra_sorts) = (0, 0);
    let n = sim.state.particles.len();
    let folder = std::env::temp_dir().join(format!("emps-bench-{}", std::process::id()));
    let mut observer = emps_io::instruments::InstrumentObserver::new(&folder, bench_instruments(a.instruments, a.loads, a.spacing), None)?;
    let mut observing = std::time::Duration::ZERO;
    let t = Instant::now();
    for _ in 0..a.steps {
        sim.advance()?;
        if !observer.is_empty() {
            let o = Instant::now();
            observer.observe(&sim)?;
            observing += o.elapsed();
        }
    }
    observer.flush()?;
    let wall = t.elapsed().as_secs_f64() - observing.as_secs_f64();
    let observing = observing.as_secs_f64() * 1e3 / a.steps as f64;
    let _ = std::fs::remove_dir_all(&folder);
    let rate = (n as f64 * a.steps as f64) / wall;
    let counts = sim.state.particles.counts();
    // The stages' work scales with the fluid particles (walls and dummies only answer them), so
    // this is the figure to compare between cases of other wall-to-fluid ratios.
    let fluid_rate = (counts[Kind::Fluid as usize] as f64 * a.steps as f64) / wall;
    let stages: Vec<(String, f64)> =
        sim.timers.stages().iter().map(|(k, d)| (k.to_string(), d.as_secs_f64() * 1e3 / a.steps as f64)).collect();
    if a.json {
        let j = serde_json::json!({
            "particles": n, "fluid": counts[Kind::Fluid as usize], "wall": counts[Kind::Wall as usize], "dummy": counts[Kind::Dummy as usize],
            "steps": a.steps, "seconds": wall, "particle_steps_per_second": rate, "fluid_particle_steps_per_second": fluid_rate,
            "threads": rayon::current_num_threads(),
            "bytes_per_particle": sim.bytes_per_particle(), "ms_per_step": stages.iter().map(|(k, v)| (k.clone(), serde_json::json!(v))).collect::<serde_json::Map<_, _>>(),
            "grid_rebuilds_at_step_start": sim.sorts,
            "grid_rebuilds_within_steps": sim.extra_sorts,
            "wide_filter": sim.wide_filter(),
            "filter": sim.filter().name(),
            "instruments": a.instruments,
            "loads": a.loads,
            "instruments_ms_per_step": observing,
            "density_diffusion": a.density_diffusion,
            "packing_correction": a.packing_correction,
            "packing_time": a.packing_time,
            "fused_diffusion": a.fused_diffusion,
        });
        println!("{}", serde_json::to_string_pretty(&j)?);
    } else {
        println!(
            "3D dam break, l0 = {} m: {n} particles ({} fluid, {} wall, {} dummy), {} threads, {} neighbour filter{}",
            a.spacing,
            counts[0],
            counts[1],
            counts[2],
            rayon::current_num_threads(),
            sim.filter().name(),
            if a.density_diffusion > 0.0 { format!(", density diffusion {}", a.density_diffusion) } else { String::new() }
                + &if a.packing_correction > 0.0 {
                    format!(", packing correction {}", a.packing_correction)
                        + &if a.packing_time > 0.0 { format!(" (averaged over {} s)", a.packing_time) } else { String::new() }
                } else {
                    String::new()
                }
                + if a.fused_diffusion && a.density_diffusion > 0.0 { " (its step in the gradient's pass)" } else { "" }
        );
        println!(
            "{} steps in {wall:.3} s: {:.3} million particle-steps/s ({:.3} million fluid particle-steps/s), {:.1} bytes per particle",
            a.steps,
            rate / 1e6,
            fluid_rate / 1e6,
            sim.bytes_per_particle()
        );
        let per: Vec<String> = stages.iter().map(|(k, v)| format!("{k} {v:.2}")).collect();
        println!("ms per step: {} (grid rebuilds: {} at step start, {} within steps)", per.join(", "), sim.sorts, sim.extra_sorts);
        if a.instruments + a.loads > 0 {
            let step = wall * 1e3 / a.steps as f64;
            println!(
                "{} point instruments and {} loads sampled every step: {observing:.3} ms per step, {:.2} % of the step's {step:.2} ms",
                a.instruments,
                a.loads,
                100.0 * observing / step
            );
        }
    }
    Ok(())
}

fn set_filter(sim: &mut Simulation, a: &BenchArgs) -> Result<()> {
    if let Some(f) = &a.filter {
        let want = match f.to_ascii_lowercase().as_str() {
            "sse2" => emps_solver::Filter::Sse2,
            "avx2" => emps_solver::Filter::Avx2,
            "avx512" | "avx-512" => emps_solver::Filter::Avx512,
            other => anyhow::bail!("--filter: '{other}' is not sse2, avx2 or avx512"),
        };
        let used = sim.set_filter(want);
        if used != want {
            eprintln!("this CPU has no {}: using {}", want.name(), used.name());
        }
    }
    Ok(())
}

/// The benchmark split over the ranks of `comm`: rank 0 prints the rate over all particles and
/// each rank's particles, halo, bytes sent and time in exchanges per step.
fn split(a: &BenchArgs, comm: std::sync::Arc<dyn emps_solver::Comm>) -> Result<()> {
    if a.instruments + a.loads > 0 {
        anyhow::bail!("--instruments and --loads time the instruments on one rank; leave them out of a split benchmark");
    }
    let mut sim = dam_break(a)?;
    set_filter(&mut sim, a)?;
    let n = sim.state.particles.len();
    Simulation::check_ranks(&sim.params, comm.size())?;
    sim.distribute(comm.clone())?;
    for _ in 0..20 {
        sim.advance()?;
    }
    sim.timers = Default::default();
    let before = sim.comm_stats();
    let t = Instant::now();
    for _ in 0..a.steps {
        sim.advance()?;
    }
    let wall = t.elapsed().as_secs_f64();
    let after = sim.comm_stats();
    let steps = a.steps as f64;
    let mine = serde_json::json!({
        "rank": after.rank,
        "owned": after.owned,
        "halo": after.halo,
        "interior": after.interior,
        "bytes_sent_per_step": (after.bytes_sent - before.bytes_sent) as f64 / steps,
        "exchange_ms_per_step": (after.seconds - before.seconds) * 1e3 / steps,
        "seconds": wall,
    });
    let all: Vec<serde_json::Value> =
        comm.all_gather(mine.to_string().into_bytes()).iter().filter_map(|b| serde_json::from_slice(b).ok()).collect();
    if comm.rank() != 0 {
        return Ok(());
    }
    // The slowest rank sets the pace.
    let wall = all.iter().filter_map(|r| r["seconds"].as_f64()).fold(wall, f64::max);
    let rate = n as f64 * steps / wall;
    if a.json {
        let j = serde_json::json!({
            "particles": n, "steps": a.steps, "seconds": wall, "particle_steps_per_second": rate,
            "ranks": comm.size(), "threads_per_rank": rayon::current_num_threads(), "filter": sim.filter().name(),
            "per_rank": all,
        });
        println!("{}", serde_json::to_string_pretty(&j)?);
    } else {
        println!(
            "3D dam break, l0 = {} m: {n} particles on {} ranks x {} threads, {} neighbour filter",
            a.spacing,
            comm.size(),
            rayon::current_num_threads(),
            sim.filter().name()
        );
        println!("{} steps in {wall:.3} s: {:.3} million particle-steps/s", a.steps, rate / 1e6);
        for r in &all {
            println!(
                "rank {}: {} particles ({} interior) + {} halo, {:.0} bytes sent per step, {:.3} ms per step in exchanges",
                r["rank"],
                r["owned"],
                r["interior"],
                r["halo"],
                r["bytes_sent_per_step"].as_f64().unwrap_or(0.0),
                r["exchange_ms_per_step"].as_f64().unwrap_or(0.0)
            );
        }
    }
    Ok(())
}
