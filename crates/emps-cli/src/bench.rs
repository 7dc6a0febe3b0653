//! `emps bench`: particle-steps per second of the solver on the standard 3D dam break.

use std::time::Instant;

use anyhow::Result;
use clap::Args;
use emps_solver::{build_scene, Box3, Kind, Parameters, SceneSpec, Simulation, TankSpec};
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
}

/// The benchmark case: a water column 0.1 m long (x), 0.3 m across (y), 0.2 m high, at one end of
/// a tank five columns long (0.5 x 0.3 x 0.22 m inside), 2 wall + 2 dummy layers, released at t = 0.
pub fn dam_break(l0: f64) -> Result<Simulation> {
    let interior = Box3 { min: DVec3::ZERO, max: DVec3::new(0.5, 0.3, 0.22) };
    let spec = SceneSpec {
        spacing: l0,
        origin: DVec3::ZERO,
        tank: Some(TankSpec { interior, wall_layers: 2, dummy_layers: 2 }),
        fluids: vec![Box3 { min: DVec3::ZERO, max: DVec3::new(0.1, 0.3, 0.2) }],
        gates: vec![],
        solids: vec![],
        bodies: vec![],
    };
    let (particles, gates, bodies, _) = build_scene(&spec)?;
    let u_max = (2.0 * 9.81 * 0.2f64).sqrt();
    let margin = DVec3::splat(6.0 * l0);
    let params = Parameters::new(l0, u_max, interior.min - margin, interior.max + margin + DVec3::new(0.0, 0.0, 0.2));
    Ok(Simulation::new(params, particles, gates, bodies)?)
}

pub fn run(a: BenchArgs) -> Result<()> {
    if let Some(t) = a.threads {
        rayon::ThreadPoolBuilder::new().num_threads(t).build_global()?;
    }
    let mut sim = dam_break(a.spacing)?;
    for _ in 0..20 {
        sim.advance()?;
    }
    sim.timers = Default::default();
    (sim.sorts, sim.extra_sorts) = (0, 0);
    let n = sim.particles.len();
    let t = Instant::now();
    for _ in 0..a.steps {
        sim.advance()?;
    }
    let wall = t.elapsed().as_secs_f64();
    let rate = (n as f64 * a.steps as f64) / wall;
    let counts = sim.particles.counts();
    let stages: Vec<(String, f64)> =
        sim.timers.stages().iter().map(|(k, d)| (k.to_string(), d.as_secs_f64() * 1e3 / a.steps as f64)).collect();
    if a.json {
        let j = serde_json::json!({
            "particles": n, "fluid": counts[Kind::Fluid as usize], "wall": counts[Kind::Wall as usize], "dummy": counts[Kind::Dummy as usize],
            "steps": a.steps, "seconds": wall, "particle_steps_per_second": rate, "threads": rayon::current_num_threads(),
            "bytes_per_particle": sim.bytes_per_particle(), "ms_per_step": stages.iter().map(|(k, v)| (k.clone(), serde_json::json!(v))).collect::<serde_json::Map<_, _>>(),
            "grid_rebuilds_at_step_start": sim.sorts,
            "grid_rebuilds_within_steps": sim.extra_sorts,
            "wide_filter": sim.wide_filter(),
        });
        println!("{}", serde_json::to_string_pretty(&j)?);
    } else {
        println!(
            "3D dam break, l0 = {} m: {n} particles ({} fluid, {} wall, {} dummy), {} threads, {} neighbour filter",
            a.spacing,
            counts[0],
            counts[1],
            counts[2],
            rayon::current_num_threads(),
            if sim.wide_filter() { "AVX-512" } else { "SSE2" }
        );
        println!(
            "{} steps in {wall:.3} s: {:.3} million particle-steps/s, {:.1} bytes per particle",
            a.steps,
            rate / 1e6,
            sim.bytes_per_particle()
        );
        let per: Vec<String> = stages.iter().map(|(k, v)| format!("{k} {v:.2}")).collect();
        println!("ms per step: {} (grid rebuilds: {} at step start, {} within steps)", per.join(", "), sim.sorts, sim.extra_sorts);
    }
    Ok(())
}
