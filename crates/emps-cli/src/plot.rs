//! `emps plot DIR [DIR...] -o FILE.png`: the rigid bodies' trajectories of one or more runs in one
//! picture (displacement of the centre of mass and rotation angle against time).

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use clap::Args;
use glam::DQuat;
use plotters::prelude::*;

#[derive(Args)]
pub struct PlotArgs {
    /// Output folders of runs (each with a bodies.csv).
    #[arg(required = true)]
    pub runs: Vec<PathBuf>,
    /// PNG file to write.
    #[arg(long, short)]
    pub output: PathBuf,
    /// Legend labels, one per run, comma-separated (default: the folder names).
    #[arg(long)]
    pub labels: Option<String>,
}

/// (time, body name, x, y, z, quaternion) rows of a bodies.csv.
type Track = Vec<(f64, String, [f64; 3], DQuat)>;

fn read_bodies(dir: &Path) -> Result<Track> {
    let path = dir.join("bodies.csv");
    let mut reader = csv::ReaderBuilder::new()
        .has_headers(true)
        .flexible(true)
        .from_path(&path)
        .with_context(|| format!("{}: cannot read", path.display()))?;
    let mut out = Vec::new();
    for (n, record) in reader.records().enumerate() {
        let line = n + 2;
        let c = record.with_context(|| format!("{}:{line}: not a CSV row", path.display()))?;
        if c.len() < 10 {
            bail!("{}:{line}: expected at least 10 columns (time,body,name,x,y,z,qw,qx,qy,qz,...)", path.display());
        }
        let num = |k: usize| -> Result<f64> {
            c[k].parse::<f64>().with_context(|| format!("{}:{line}: column {} is not a number", path.display(), k + 1))
        };
        out.push((num(0)?, c[2].to_string(), [num(3)?, num(4)?, num(5)?], DQuat::from_xyzw(num(7)?, num(8)?, num(9)?, num(6)?)));
    }
    if out.is_empty() {
        bail!("{}: no rows", path.display());
    }
    Ok(out)
}

pub fn run(a: PlotArgs) -> Result<()> {
    if a.output.extension().and_then(|e| e.to_str()).map(|e| e.to_ascii_lowercase()).as_deref() != Some("png") {
        bail!("{}: the output must be a .png file", a.output.display());
    }
    let labels: Vec<String> = match &a.labels {
        Some(l) => l.split(',').map(|s| s.trim().to_string()).collect(),
        None => a.runs.iter().map(|r| r.file_name().map(|n| n.to_string_lossy().to_string()).unwrap_or_default()).collect(),
    };
    if labels.len() != a.runs.len() {
        bail!("--labels has {} names for {} runs", labels.len(), a.runs.len());
    }
    // Series: (label, [(t, dx, dz, angle)]) per run and body.
    let mut series = Vec::new();
    for (run, label) in a.runs.iter().zip(&labels) {
        let rows = read_bodies(run)?;
        let mut names: Vec<String> = rows.iter().map(|r| r.1.clone()).collect();
        names.dedup();
        names.sort();
        names.dedup();
        for name in names {
            let mine: Vec<_> = rows.iter().filter(|r| r.1 == name).collect();
            let (x0, q0) = (mine[0].2, mine[0].3);
            let pts: Vec<(f64, f64, f64, f64)> = mine
                .iter()
                .map(|r| {
                    let turn = (r.3 * q0.inverse()).normalize();
                    (r.0, r.2[0] - x0[0], r.2[2] - x0[2], 2.0 * turn.w.abs().min(1.0).acos().to_degrees())
                })
                .collect();
            let l = if mine.len() == rows.len() { label.clone() } else { format!("{label} {name}") };
            series.push((l, pts));
        }
    }
    plotters::style::register_font("sans-serif", FontStyle::Normal, epaint_default_fonts::UBUNTU_LIGHT)
        .map_err(|_| anyhow::anyhow!("cannot load the built-in font"))?;
    let t_max = series.iter().flat_map(|s| s.1.iter().map(|p| p.0)).fold(0.0, f64::max).max(1e-6);
    let span = |f: &dyn Fn(&(f64, f64, f64, f64)) -> f64| {
        let (lo, hi) = series.iter().flat_map(|s| s.1.iter().map(f)).fold((0.0f64, 0.0f64), |a, v| (a.0.min(v), a.1.max(v)));
        let pad = 0.05 * (hi - lo).max(1e-3);
        (lo - pad, hi + pad)
    };
    let draw = || -> Result<(), Box<dyn std::error::Error>> {
        let root = BitMapBackend::new(&a.output, (1000, 900)).into_drawing_area();
        root.fill(&WHITE)?;
        let panels = root.split_evenly((3, 1));
        let colours =
            [RGBColor(31, 119, 180), RGBColor(214, 39, 40), RGBColor(44, 160, 44), RGBColor(148, 103, 189), RGBColor(255, 127, 14)];
        let specs: [(&str, &dyn Fn(&(f64, f64, f64, f64)) -> f64); 3] =
            [("x displacement (m)", &|p| p.1), ("z displacement (m)", &|p| p.2), ("rotation (degrees)", &|p| p.3)];
        for (panel, (title, f)) in panels.iter().zip(specs) {
            let (lo, hi) = span(f);
            let mut chart = ChartBuilder::on(panel)
                .margin(12)
                .x_label_area_size(36)
                .y_label_area_size(70)
                .caption(title, ("sans-serif", 20))
                .build_cartesian_2d(0.0..t_max, lo..hi)?;
            chart.configure_mesh().x_desc("time (s)").label_style(("sans-serif", 14)).draw()?;
            for (k, (label, pts)) in series.iter().enumerate() {
                let c = colours[k % colours.len()];
                chart
                    .draw_series(LineSeries::new(pts.iter().map(|p| (p.0, f(p))), c.stroke_width(2)))?
                    .label(label.as_str())
                    .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], c.stroke_width(2)));
            }
            chart.configure_series_labels().background_style(WHITE.mix(0.8)).border_style(BLACK).label_font(("sans-serif", 14)).draw()?;
        }
        root.present()?;
        Ok(())
    };
    draw().map_err(|e| anyhow::anyhow!("{}: cannot draw: {e}", a.output.display()))?;
    println!("wrote {}", a.output.display());
    Ok(())
}
