//! `emps plot DIR [DIR...] -o FILE.png|FILE.svg`: the rigid bodies' motion in one or more runs,
//! in one picture: the centre of mass's displacement along x, y (sideways) and z, the rotation
//! angle, and the fluid and contact forces' magnitudes against time, with one legend and a
//! dashed line where each run's gates start to move; with `--armour`, the armour layers' damage
//! over time from armour.csv.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use clap::Args;
use glam::{DQuat, DVec3};
use plotters::coord::Shift;
use plotters::prelude::*;

#[derive(Args)]
pub struct PlotArgs {
    /// Output folders of runs (each with a bodies.csv).
    #[arg(required = true)]
    pub runs: Vec<PathBuf>,
    /// PNG or SVG file to write (by its extension).
    #[arg(long, short)]
    pub output: PathBuf,
    /// Legend labels, one per run, comma-separated (default: the folder names).
    #[arg(long)]
    pub labels: Option<String>,
    /// Draw the armour layers' damage from armour.csv instead (blocks displaced, N_od, the
    /// largest and mean displacement, the largest rotation against time; a line per layer).
    #[arg(long)]
    pub armour: bool,
}

/// armour.csv's rows by layer: per point t, moved, n_od, max displacement, mean displacement,
/// max rotation.
fn read_armour(dir: &Path) -> Result<Vec<Vec<Point>>> {
    let path = dir.join("armour.csv");
    let mut reader = csv::ReaderBuilder::new()
        .has_headers(true)
        .from_path(&path)
        .with_context(|| format!("{}: cannot read (was the run's case without [[armour]]?)", path.display()))?;
    let mut layers: Vec<Vec<Point>> = Vec::new();
    for (n, record) in reader.records().enumerate() {
        let line = n + 2;
        let c = record.with_context(|| format!("{}:{line}: not a CSV row", path.display()))?;
        let num = |k: usize| -> Result<f64> {
            c.get(k)
                .and_then(|v| v.parse::<f64>().ok())
                .with_context(|| format!("{}:{line}: column {} is not a number", path.display(), k + 1))
        };
        let layer = num(1)? as usize;
        if layers.len() <= layer {
            layers.resize(layer + 1, Vec::new());
        }
        layers[layer].push([num(0)?, num(3)?, num(4)?, num(5)?, num(6)?, num(7)?, 0.0]);
    }
    if layers.iter().all(|l| l.is_empty()) {
        bail!("{}: no rows", path.display());
    }
    Ok(layers)
}

/// One row of a bodies.csv: time, body name, position, quaternion, fluid force, contact force.
struct Row {
    t: f64,
    name: String,
    x: DVec3,
    q: DQuat,
    fluid: DVec3,
    contact: DVec3,
}

fn read_bodies(dir: &Path) -> Result<Vec<Row>> {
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
        if c.len() < 25 {
            bail!("{}:{line}: expected 25 columns (time,body,name,x,y,z,qw,qx,qy,qz,...,contact_fz)", path.display());
        }
        let num = |k: usize| -> Result<f64> {
            c[k].parse::<f64>().with_context(|| format!("{}:{line}: column {} is not a number", path.display(), k + 1))
        };
        let v = |k: usize| -> Result<DVec3> { Ok(DVec3::new(num(k)?, num(k + 1)?, num(k + 2)?)) };
        out.push(Row {
            t: num(0)?,
            name: c[2].to_string(),
            x: v(3)?,
            q: DQuat::from_xyzw(num(7)?, num(8)?, num(9)?, num(6)?),
            fluid: v(16)?,
            contact: v(22)?,
        });
    }
    if out.is_empty() {
        bail!("{}: no rows", path.display());
    }
    Ok(out)
}

/// When the run's gates start to move, from its copy of the case (none without one).
fn gate_times(dir: &Path) -> Vec<f64> {
    let Ok(v) = crate::render::run_case(dir) else { return Vec::new() };
    v.get("gate")
        .and_then(|g| g.as_array())
        .map(|gates| {
            gates.iter().filter_map(|g| g.get("start_time").and_then(|t| t.as_float().or(t.as_integer().map(|i| i as f64)))).collect()
        })
        .unwrap_or_default()
}

/// Per point: t, dx, dy, dz, rotation (degrees), |fluid force|, |contact force|.
type Point = [f64; 7];

const PANELS: [&str; 6] = [
    "x displacement (m)",
    "y displacement, sideways (m)",
    "z displacement (m)",
    "rotation (degrees)",
    "fluid force (N)",
    "contact force (N)",
];

const ARMOUR_PANELS: [&str; 6] = [
    "blocks displaced by more than D_n / 2",
    "damage number N_od",
    "largest displacement (m)",
    "mean displacement (m)",
    "largest rotation (degrees)",
    "",
];

fn draw<DB: DrawingBackend>(
    root: DrawingArea<DB, Shift>,
    series: &[(String, Vec<Point>)],
    gates: &[f64],
    titles: &[&str; 6],
) -> Result<(), Box<dyn std::error::Error>>
where
    DB::ErrorType: 'static,
{
    root.fill(&WHITE)?;
    let t_max = series.iter().flat_map(|s| s.1.iter().map(|p| p[0])).fold(0.0, f64::max).max(1e-6);
    let colours = [RGBColor(31, 119, 180), RGBColor(214, 39, 40), RGBColor(44, 160, 44), RGBColor(148, 103, 189), RGBColor(255, 127, 14)];
    let panels = root.split_evenly((3, 2));
    for (k, panel) in panels.iter().enumerate() {
        if titles[k].is_empty() {
            continue;
        }
        let f = |p: &Point| p[k + 1];
        let (lo, hi) = series.iter().flat_map(|s| s.1.iter().map(f)).fold((0.0f64, 0.0f64), |a, v| (a.0.min(v), a.1.max(v)));
        // A count of blocks: at least one block's height.
        let hi = if titles[k].starts_with("blocks") { hi.max(1.0) } else { hi };
        let pad = 0.05 * (hi - lo).max(1e-3);
        let (lo, hi) = (lo - pad, hi + pad);
        let mut chart = ChartBuilder::on(panel)
            .margin(12)
            .x_label_area_size(36)
            .y_label_area_size(70)
            .caption(titles[k], ("sans-serif", 20))
            .build_cartesian_2d(0.0..t_max, lo..hi)?;
        chart.configure_mesh().x_desc("time (s)").label_style(("sans-serif", 14)).draw()?;
        for &g in gates {
            let grey = RGBColor(110, 110, 110);
            let dashes = (0..40).map(|i| lo + (hi - lo) * i as f64 / 40.0).collect::<Vec<_>>();
            chart.draw_series(
                dashes.chunks(2).filter(|c| c.len() == 2).map(|c| PathElement::new(vec![(g, c[0]), (g, c[1])], grey.stroke_width(1))),
            )?;
        }
        for (n, (label, pts)) in series.iter().enumerate() {
            let c = colours[n % colours.len()];
            let s = chart.draw_series(LineSeries::new(pts.iter().map(|p| (p[0], f(p))), c.stroke_width(2)))?;
            // One legend, in the first panel.
            if k == 0 {
                s.label(label.as_str()).legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], c.stroke_width(2)));
            }
        }
        if k == 0 {
            if !gates.is_empty() {
                chart
                    .draw_series(std::iter::once(PathElement::new(vec![(0.0, lo), (0.0, lo)], RGBColor(110, 110, 110).stroke_width(1))))?
                    .label("gate starts to move")
                    .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], RGBColor(110, 110, 110).stroke_width(1)));
            }
            chart.configure_series_labels().background_style(WHITE.mix(0.8)).border_style(BLACK).label_font(("sans-serif", 14)).draw()?;
        }
    }
    root.present()?;
    Ok(())
}

pub fn run(a: PlotArgs) -> Result<()> {
    let ext = a.output.extension().and_then(|e| e.to_str()).map(|e| e.to_ascii_lowercase());
    if !matches!(ext.as_deref(), Some("png") | Some("svg")) {
        bail!("{}: the output must be a .png or .svg file", a.output.display());
    }
    let labels: Vec<String> = match &a.labels {
        Some(l) => l.split(',').map(|s| s.trim().to_string()).collect(),
        None => a.runs.iter().map(|r| r.file_name().map(|n| n.to_string_lossy().to_string()).unwrap_or_default()).collect(),
    };
    if labels.len() != a.runs.len() {
        bail!("--labels has {} names for {} runs", labels.len(), a.runs.len());
    }
    let mut series: Vec<(String, Vec<Point>)> = Vec::new();
    let mut gates: Vec<f64> = Vec::new();
    for (run, label) in a.runs.iter().zip(&labels) {
        if a.armour {
            gates.extend(gate_times(run));
            let layers = read_armour(run)?;
            let many = layers.len() > 1;
            for (k, pts) in layers.into_iter().enumerate() {
                series.push((if many { format!("{label} layer {k}") } else { label.clone() }, pts));
            }
            continue;
        }
        let rows = read_bodies(run)?;
        gates.extend(gate_times(run));
        let mut names: Vec<String> = rows.iter().map(|r| r.name.clone()).collect();
        names.sort();
        names.dedup();
        for name in &names {
            let mine: Vec<&Row> = rows.iter().filter(|r| &r.name == name).collect();
            let (x0, q0) = (mine[0].x, mine[0].q);
            let pts = mine
                .iter()
                .map(|r| {
                    let turn = (r.q * q0.inverse()).normalize();
                    let d = r.x - x0;
                    [r.t, d.x, d.y, d.z, 2.0 * turn.w.abs().min(1.0).acos().to_degrees(), r.fluid.length(), r.contact.length()]
                })
                .collect();
            let l = if names.len() == 1 { label.clone() } else { format!("{label} {name}") };
            series.push((l, pts));
        }
    }
    gates.sort_by(f64::total_cmp);
    gates.dedup();
    plotters::style::register_font("sans-serif", FontStyle::Normal, epaint_default_fonts::UBUNTU_LIGHT)
        .map_err(|_| anyhow::anyhow!("cannot load the built-in font"))?;
    let size = (1400, 1100);
    let titles = if a.armour { &ARMOUR_PANELS } else { &PANELS };
    let result = if ext.as_deref() == Some("svg") {
        draw(SVGBackend::new(&a.output, size).into_drawing_area(), &series, &gates, titles)
    } else {
        draw(BitMapBackend::new(&a.output, size).into_drawing_area(), &series, &gates, titles)
    };
    result.map_err(|e| anyhow::anyhow!("{}: cannot draw: {e}", a.output.display()))?;
    Ok(())
}
