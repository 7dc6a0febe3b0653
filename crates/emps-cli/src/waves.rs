//! `emps waves RUN`: the waves a run's gauges saw. For each `[[gauge]]` over a time window: the
//! zero up-crossing waves (count, mean height, significant height H1/3, mean period), and, for
//! a regular paddle, the height of the fitted harmonic at its period against the target; for a
//! pair of gauges, the incident and reflected waves and the reflection coefficient by Goda and
//! Suzuki (1976). Reads `summary.json` (gauge positions, paddle) and `instruments/*.csv`.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use clap::Args;
use emps_solver::waves;

#[derive(Args)]
pub struct WavesArgs {
    /// Output folder of a run with gauges.
    pub run: PathBuf,
    /// Start of the window (s; default: the paddle's ramp end plus the travel of the slowest
    /// energy to the farthest gauge at the group velocity, or 0).
    #[arg(long, allow_negative_numbers = true)]
    pub from: Option<f64>,
    /// End of the window (s; default: the end of the records).
    #[arg(long, allow_negative_numbers = true)]
    pub to: Option<f64>,
    /// Wave period for the harmonic fit and the reflection (s; default: the regular paddle's).
    #[arg(long)]
    pub period: Option<f64>,
    /// Still-water depth (m; default: the paddle's).
    #[arg(long)]
    pub depth: Option<f64>,
    /// Two gauges, by name, for the reflection analysis: NEAR,FAR along the wave's direction.
    #[arg(long)]
    pub pair: Option<String>,
    /// Also write the results as JSON to this file.
    #[arg(long, short)]
    pub output: Option<PathBuf>,
}

struct Gauge {
    name: String,
    x: [f64; 2],
    time: Vec<f64>,
    level: Vec<f64>,
}

fn read_gauge(run: &Path, name: &str, file: &str, x: [f64; 2]) -> Result<Gauge> {
    let path = run.join(file);
    let text = std::fs::read_to_string(&path).with_context(|| format!("{}: cannot read", path.display()))?;
    let (mut time, mut level) = (Vec::new(), Vec::new());
    for (n, l) in text.lines().enumerate().skip(1) {
        let mut c = l.split(',');
        let mut num = || -> Result<f64> {
            c.next()
                .and_then(|v| v.trim().parse::<f64>().ok())
                .with_context(|| format!("{}:{}: expected time and level as numbers", path.display(), n + 1))
        };
        time.push(num()?);
        level.push(num()?);
    }
    Ok(Gauge { name: name.to_string(), x, time, level })
}

fn window(g: &Gauge, from: f64, to: f64) -> (Vec<f64>, Vec<f64>) {
    let keep: Vec<usize> = (0..g.time.len()).filter(|&i| g.time[i] >= from && g.time[i] <= to).collect();
    (keep.iter().map(|&i| g.time[i]).collect(), keep.iter().map(|&i| g.level[i]).collect())
}

pub fn run(a: WavesArgs) -> Result<()> {
    let summary_path = a.run.join("summary.json");
    let summary: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(&summary_path)
            .with_context(|| format!("{}: cannot read (is this a finished run's folder?)", summary_path.display()))?,
    )
    .with_context(|| format!("{}: not JSON", summary_path.display()))?;
    let mut gauges = Vec::new();
    for d in summary["instruments"].as_array().into_iter().flatten().filter(|d| d["kind"] == "gauge") {
        let name = d["name"].as_str().unwrap_or_default();
        let x = [d["position"][0].as_f64().unwrap_or(0.0), d["position"][1].as_f64().unwrap_or(0.0)];
        gauges.push(read_gauge(&a.run, name, d["file"].as_str().unwrap_or_default(), x)?);
    }
    if gauges.is_empty() {
        bail!("{}: the run has no [[gauge]]", summary_path.display());
    }
    let paddle = summary["paddles"].as_array().and_then(|p| p.first()).cloned().unwrap_or_default();
    let g = 9.81;
    let period = a.period.or(paddle["period_s"].as_f64());
    let depth = a.depth.or(paddle["depth_m"].as_f64());
    let target = paddle["height_m"].as_f64().filter(|_| paddle["wave"] == "regular");
    if let Some(t) = a.period {
        if !(t.is_finite() && t > 0.0) {
            bail!("--period: must be a positive number of seconds, got {t}");
        }
    }
    let end = gauges.iter().filter_map(|g| g.time.last().copied()).fold(0.0, f64::max);
    let to = a.to.unwrap_or(end);
    let from = match (a.from, period, depth) {
        (Some(f), _, _) => f,
        (None, Some(t), Some(d)) => {
            // The ramp's end reaches the farthest gauge at the group velocity.
            let k = waves::wavenumber(2.0 * std::f64::consts::PI / t, d, g);
            let c = 2.0 * std::f64::consts::PI / t / k;
            let cg = 0.5 * c * (1.0 + 2.0 * k * d / (2.0 * k * d).sinh());
            let far = gauges.iter().map(|g| g.x[0].abs().max(g.x[1].abs())).fold(0.0, f64::max);
            paddle["start_time_s"].as_f64().unwrap_or(0.0) + paddle["ramp_s"].as_f64().unwrap_or(0.0) + far / cg
        }
        _ => 0.0,
    };
    if from.partial_cmp(&to) != Some(std::cmp::Ordering::Less) {
        bail!("the window {from:.3} s to {to:.3} s is empty (--from, --to; the records end at {end:.3} s)");
    }
    println!("{}: waves from t = {from:.3} s to {to:.3} s", a.run.display());
    if let (Some(t), Some(h)) = (period, target) {
        println!("  target: H = {h} m, T = {t} s");
    }
    let mut rows = Vec::new();
    println!(
        "  {:<12} {:>8} {:>6} {:>10} {:>10} {:>9} {:>10} {:>7} {:>7}",
        "gauge", "x (m)", "waves", "H mean", "H 1/3", "T mean", "H harm.", "H/Ht", "T/Tt"
    );
    for gauge in &gauges {
        let (t, z) = window(gauge, from, to);
        let w = waves::zero_crossing(&t, &z);
        let n = w.len();
        let mean = |f: &dyn Fn(&waves::CrossedWave) -> f64| if n > 0 { w.iter().map(f).sum::<f64>() / n as f64 } else { f64::NAN };
        let (hm, tm) = (mean(&|w| w.height), mean(&|w| w.period));
        let mut hs: Vec<f64> = w.iter().map(|w| w.height).collect();
        hs.sort_by(|a, b| b.total_cmp(a));
        let third = (n / 3).max(1).min(n);
        let h13 = if n > 0 { hs[..third].iter().sum::<f64>() / third as f64 } else { f64::NAN };
        let harmonic =
            period.and_then(|p| waves::fit_harmonic(&t, &z, 2.0 * std::f64::consts::PI / p)).map(|(a, b)| 2.0 * (a * a + b * b).sqrt());
        let hr = match (harmonic, target) {
            (Some(h), Some(ht)) => h / ht,
            _ => f64::NAN,
        };
        let tr = period.map(|p| tm / p).unwrap_or(f64::NAN);
        let hh = harmonic.unwrap_or(f64::NAN);
        println!(
            "  {:<12} {:>8.3} {:>6} {:>10.5} {:>10.5} {:>9.4} {:>10.5} {:>7.3} {:>7.3}",
            gauge.name, gauge.x[0], n, hm, h13, tm, hh, hr, tr
        );
        let num = |v: f64| if v.is_finite() { serde_json::json!(v) } else { serde_json::Value::Null };
        rows.push(serde_json::json!({ "gauge": gauge.name, "position": gauge.x, "waves": n, "mean_height_m": num(hm), "significant_height_m": num(h13),
            "mean_period_s": num(tm), "harmonic_height_m": num(hh), "height_to_target": num(hr), "period_to_target": num(tr) }));
    }
    let mut reflection = serde_json::Value::Null;
    if let Some(pair) = &a.pair {
        let names: Vec<&str> = pair.split(',').map(str::trim).collect();
        let find = |n: &str| gauges.iter().find(|g| g.name == n);
        let (Some(g1), Some(g2)) = (names.first().and_then(|n| find(n)), names.get(1).and_then(|n| find(n))) else {
            bail!(
                "--pair: '{pair}' must name two of the run's gauges ({})",
                gauges.iter().map(|g| g.name.as_str()).collect::<Vec<_>>().join(", ")
            );
        };
        let (Some(t), Some(d)) = (period, depth) else {
            bail!("--pair needs the period and depth (--period, --depth, or a regular paddle)")
        };
        let omega = 2.0 * std::f64::consts::PI / t;
        let k = waves::wavenumber(omega, d, g);
        let spacing = ((g2.x[0] - g1.x[0]).powi(2) + (g2.x[1] - g1.x[1]).powi(2)).sqrt();
        let (t1, z1) = window(g1, from, to);
        let (_, z2) = window(g2, from, to);
        if z1.len() != z2.len() {
            bail!("--pair: gauges {} and {} must be sampled at the same times", g1.name, g2.name);
        }
        match waves::incident_reflected(&t1, &z1, &z2, omega, k, spacing) {
            Some((ai, ar)) => {
                println!(
                    "  reflection (Goda and Suzuki, gauges {} and {} {:.3} m = {:.3} L apart): incident H = {:.5} m, reflected H = {:.5} m, Kr = {:.3}",
                    g1.name,
                    g2.name,
                    spacing,
                    spacing * k / (2.0 * std::f64::consts::PI),
                    2.0 * ai,
                    2.0 * ar,
                    ar / ai
                );
                reflection = serde_json::json!({ "gauges": [g1.name, g2.name], "spacing_m": spacing, "incident_height_m": 2.0 * ai, "reflected_height_m": 2.0 * ar, "coefficient": ar / ai });
            }
            None => bail!(
                "--pair: gauges {:.3} m apart are {:.3} wavelengths apart, where the two-gauge method cannot separate the waves; choose gauges 0.05 to 0.45 L apart",
                spacing,
                spacing * k / (2.0 * std::f64::consts::PI)
            ),
        }
    }
    if let Some(out) = &a.output {
        emps_io::write_atomic(out, |w| {
            use std::io::Write;
            let doc = serde_json::json!({ "run": a.run.display().to_string(), "from_s": from, "to_s": to, "period_s": period, "depth_m": depth, "target_height_m": target, "gauges": rows, "reflection": reflection });
            w.write_all(serde_json::to_string_pretty(&doc).unwrap_or_default().as_bytes())
        })?;
    }
    Ok(())
}
