//! Instruments end to end: still water read by gauges, pressure sensors, probes and loads; a
//! resumed run continues the instruments' files byte for byte; bad instruments are refused
//! before any step with the line and field.

use std::path::{Path, PathBuf};
mod common;

use common::{emps, ok, s};

/// Still water 0.15 m deep in a 0.1 m x 0.1 m tank at l0 = 1 cm, with instruments.
fn still_case(dir: &Path, end_time: f64, instruments: &str) -> PathBuf {
    let text = format!(
        r#"
[simulation]
spacing = 0.01
end_time = {end_time}

[output]
interval = 0.1
checkpoint_interval = 0.4
snapshots = false

[tank]
min = [0.0, 0.0, 0.0]
max = [0.1, 0.1, 0.25]

[[fluid]]
min = [0.0, 0.0, 0.0]
max = [0.1, 0.1, 0.15]
{instruments}
"#
    );
    let p = dir.join("still.toml");
    std::fs::write(&p, text).unwrap();
    p
}

const INSTRUMENTS: &str = r#"
[[gauge]]
name = "level"
position = [0.05, 0.05]
[[pressure_sensor]]
name = "floor"
position = [0.05, 0.05, 0.0]
diameter = 0.008
[[pressure_sensor]]
name = "side"
position = [0.1, 0.05, 0.04]
interval = 0.002
average = 0.005
[[pressure_sensor]]
name = "side_every_step"
position = [0.1, 0.05, 0.04]
[[probe]]
name = "middle"
position = [0.05, 0.05, 0.07]
[[load]]
name = "floor_load"
face = "floor"
[[load]]
name = "wall_load"
face = "x_max"
about = [0.1, 0.05, 0.0]
"#;

/// Mean of each column after the time column over the rows from `from` s on.
fn means(path: &Path, from: f64) -> Vec<f64> {
    let text = std::fs::read_to_string(path).unwrap();
    let rows: Vec<Vec<f64>> = text
        .lines()
        .skip(1)
        .map(|l| l.split(',').map(|v| v.parse::<f64>().unwrap()).collect())
        .filter(|r: &Vec<f64>| r[0] >= from)
        .collect();
    assert!(!rows.is_empty(), "{}", path.display());
    (1..rows[0].len()).map(|k| rows.iter().map(|r| r[k]).sum::<f64>() / rows.len() as f64).collect()
}

/// The still water is read from this time (s) to the end, 3 s: the packing correction's running
/// average (3 s) builds up from the run's start, and before it has, the water reads as with
/// density diffusion alone (over 0.4-0.8 s the side wall's load is 3.4 % short: docs/validation.md).
const FROM: f64 = 2.0;

#[test]
fn instruments_read_still_water() {
    let dir = tempfile::tempdir().unwrap();
    let case = still_case(dir.path(), 3.0, INSTRUMENTS);
    let out = dir.path().join("out");
    ok(emps(&["run", s(&case), "-o", s(&out), "--quiet"]));
    let ins = out.join("instruments");
    let header = std::fs::read_to_string(ins.join("floor_load.csv")).unwrap();
    assert!(header.starts_with("time [s],fx [N],fy [N],fz [N],mx [N m],my [N m],mz [N m]\n"));
    // Every step, or every 0.002 s.
    let summary: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(out.join("summary.json")).unwrap()).unwrap();
    let steps = summary["steps"].as_u64().unwrap() as usize;
    let rows = |n: &str| std::fs::read_to_string(ins.join(format!("{n}.csv"))).unwrap().lines().count() - 1;
    assert_eq!(rows("floor"), steps + 1);
    let dt = summary["dt"].as_f64().unwrap();
    let every = (0.002 / dt).round() as usize;
    assert_eq!(rows("side"), steps / every + 1);
    // The side sensor's trailing 5 ms mean is the mean of the same sensor's readings at the last
    // round(0.005 / dt) steps (read from a twin sampled every step).
    let table = |n: &str| -> Vec<Vec<f64>> {
        let text = std::fs::read_to_string(ins.join(format!("{n}.csv"))).unwrap();
        text.lines().skip(1).map(|l| l.split(',').map(|v| v.parse::<f64>().unwrap()).collect()).collect()
    };
    let side_header = std::fs::read_to_string(ins.join("side.csv")).unwrap();
    assert!(side_header.starts_with("time [s],pressure [Pa],x [m],y [m],z [m],pressure_mean [Pa]\n"));
    let (side, twin) = (table("side"), table("side_every_step"));
    let window = (0.005 / dt).round() as usize;
    for (r, row) in side.iter().enumerate() {
        let step = r * every;
        assert_eq!(row[1], twin[step][1], "row {r}");
        let from = (step + 1).saturating_sub(window);
        let mean = twin[from..=step].iter().map(|t| t[1]).sum::<f64>() / (step + 1 - from) as f64;
        assert!((row[5] - mean).abs() <= 1e-9 * mean.abs().max(1.0), "row {r}: {} against {mean}", row[5]);
    }
    let late: Vec<&Vec<f64>> = side.iter().filter(|row| row[0] >= FROM).collect();
    let sd = |k: usize| {
        let m = late.iter().map(|r| r[k]).sum::<f64>() / late.len() as f64;
        (late.iter().map(|r| (r[k] - m).powi(2)).sum::<f64>() / late.len() as f64).sqrt()
    };
    eprintln!("side sensor in still water: standard deviation {:.1} Pa raw, {:.1} Pa as a 5 ms mean", sd(1), sd(5));

    let (rho_g, width) = (1000.0 * 9.81, 0.1);
    let level = means(&ins.join("level.csv"), FROM)[0];
    // The column compresses under its weight (about 1 %) and its top layer is not full.
    eprintln!("gauge level {level:.4} m (filled to 0.15)");
    assert!((level - 0.15).abs() < 0.01, "level {level}");
    // The floor carries the water's weight; the side wall rho g h^2 / 2 per width, at h / 3.
    let floor = means(&ins.join("floor_load.csv"), FROM);
    let weight = rho_g * 0.1 * 0.1 * 0.15;
    eprintln!("floor load {:.3} N against the weight {weight:.3} N", -floor[2]);
    assert!((-floor[2] / weight - 1.0).abs() < 0.03, "floor {floor:?}");
    let wall = means(&ins.join("wall_load.csv"), FROM);
    let thrust = 0.5 * rho_g * level * level * width;
    eprintln!(
        "side wall load {:.3} N against rho g h^2 b / 2 = {thrust:.3} N; arm {:.4} m against h / 3 = {:.4}",
        wall[0],
        wall[4] / wall[0],
        level / 3.0
    );
    assert!((wall[0] / thrust - 1.0).abs() < 0.03, "wall {wall:?}");
    assert!((wall[4] / wall[0] - level / 3.0).abs() < 0.1 * level / 3.0, "moment arm {}", wall[4] / wall[0]);
    // Sensors on tank faces read the load on the face around them per area; the probe, the
    // fluid particles' pressures carried to the point (see docs/validation.md for a profile).
    // Still water's pressure at height z is the weight of the water above z per area:
    // rho0 g (h - z) with h = 0.15 m, the fill depth (the water's mass per area over rho0),
    // however much the column is compressed. (The water below z is compressed by under 2 %, so
    // this is at most 0.6 % high at the side sensor.) The gauge's level is not the reference: it
    // is short of h by the compression and by its own estimate of the top layer.
    let depth = 0.15;
    for (name, z, tolerance) in [("floor", 0.0, 0.02), ("side", 0.04, 0.05), ("middle", 0.07, 0.08)] {
        let p = means(&ins.join(format!("{name}.csv")), FROM)[0];
        let hydro = rho_g * (depth - z);
        eprintln!("{name}: {p:.1} Pa against rho0 g h = {hydro:.1} Pa ({:.3})", p / hydro);
        assert!((p / hydro - 1.0).abs() < tolerance, "{name}: {p} against {hydro}");
    }
    let probe = means(&ins.join("middle.csv"), FROM);
    eprintln!("probe: mean velocity {:?} m/s", &probe[1..4]);
    // The column started on the lattice still settled at t = 0.4-0.8 s, when this test read
    // from then: mean u_z -0.0087 m/s with the particles of a cell in their earlier order,
    // -0.0113 m/s sorted by id (rounding alone moves it), about 1 % of sqrt(g h); from 2 s
    // with the running average, under 2e-4 m/s.
    assert!(probe[1..4].iter().all(|v| v.abs() < 0.02) && probe[4] == 1.0, "{probe:?}");
}

#[test]
fn a_resumed_run_continues_the_instruments_byte_for_byte() {
    let dir = tempfile::tempdir().unwrap();
    let case = still_case(dir.path(), 0.2, INSTRUMENTS);
    let whole = dir.path().join("whole");
    ok(emps(&["run", s(&case), "-o", s(&whole), "--quiet"]));
    let part = dir.path().join("part");
    ok(emps(&["run", s(&case), "-o", s(&part), "--quiet", "--end-time", "0.13"]));
    ok(emps(&["run", s(&case), "--resume", s(&part), "--quiet"]));
    for name in ["level", "floor", "side", "side_every_step", "middle", "floor_load", "wall_load"] {
        let a = std::fs::read(whole.join(format!("instruments/{name}.csv"))).unwrap();
        let b = std::fs::read(part.join(format!("instruments/{name}.csv"))).unwrap();
        assert!(a == b, "{name}.csv differs after the resume");
    }
}

#[test]
fn bad_instruments_are_refused_with_line_and_field() {
    let dir = tempfile::tempdir().unwrap();
    let cases = [
        ("[[pressure_sensor]]\nposition = [0.05, 0.05, 0.07]\n", "on no surface", "pressure_sensor[0].position", 19),
        ("[[gauge]]\nposition = [0.5, 0.05]\n", "not over the tank", "gauge[0].position", 19),
        ("[[gauge]]\nposition = [0.05, 0.05]\ninterval = -1\n", "positive number of seconds", "gauge[0].interval", 20),
        ("[[probe]]\nposition = [0.05, 0.05, 0.07]\nradius = 0\n", "positive", "probe[0].radius", 20),
        ("[[load]]\nbody = \"block\"\n", "no body is named 'block'", "load[0].body", 19),
        ("[[load]]\nface = \"roof\"\n", "not one of floor", "load[0].face", 19),
        ("[[load]]\nobstacle = 0\n", "0 obstacles", "load[0].obstacle", 19),
        ("[[probe]]\nposition = [0.05, 0.05, 0.3]\n", "outside the tank", "probe[0].position", 19),
        ("[[front]]\nstart = [0.05, 0.05]\ndirection = \"up\"\n", "not one of", "front[0].direction", 20),
        ("[[front]]\nstart = [0.05, -0.05]\n", "not over the tank", "front[0].start", 19),
        ("[[front]]\nstart = [0.05, 0.05]\nthreshold = 0\n", "positive", "front[0].threshold", 20),
        (
            "[[pressure_sensor]]\nposition = [0.05, 0.05, 0.0]\nestimator = \"mean\"\n",
            "not \"load\" or \"fluid\"",
            "pressure_sensor[0].estimator",
            20,
        ),
        (
            "[[pressure_sensor]]\nposition = [0.1, 0.05, 0.05]\naverage = 0\n",
            "positive number of seconds",
            "pressure_sensor[0].average",
            20,
        ),
        (
            "[[gauge]]\nname = \"a\"\nposition = [0.05, 0.05]\n[[probe]]\nname = \"a\"\nposition = [0.05, 0.05, 0.05]\n",
            "another instrument",
            "probe[0].name",
            22,
        ),
    ];
    for (text, message, field, line) in cases {
        let case = still_case(dir.path(), 0.1, text);
        let out = dir.path().join("out_bad");
        let r = emps(&["run", s(&case), "-o", s(&out), "--quiet"]);
        let err = String::from_utf8_lossy(&r.stderr);
        assert!(!r.status.success(), "{text}");
        assert!(err.contains(message) && err.contains(field) && err.contains(&format!("still.toml:{line}:")), "{text}: {err}");
        assert!(!out.join("log.csv").exists(), "{text}: a step was run");
        let _ = std::fs::remove_dir_all(&out);
    }
}

/// A front probe on a small dam break (a column 0.1 m wide and 0.1 m high in a tank 0.4 m long):
/// it starts at the column's face, only moves forward (by less than l0 / 2 back at most, the
/// resolution of its gauges), and runs at the speed a dam break has (Ritter's 2 sqrt(g H) is
/// the upper bound of a frictionless front; the measured surge runs at about 1.3 to 1.5 sqrt(g H)).
#[test]
fn a_front_probe_follows_a_dam_break() {
    let dir = tempfile::tempdir().unwrap();
    let text = r#"
[simulation]
spacing = 0.01
end_time = 0.25

[output]
interval = 0.05
snapshots = false
checkpoint_interval = 0

[tank]
min = [0.0, 0.0, 0.0]
max = [0.4, 0.04, 0.2]

[[fluid]]
min = [0.0, 0.0, 0.0]
max = [0.1, 0.04, 0.1]

[[front]]
name = "front"
start = [0.005, 0.02]
interval = 0.005
"#;
    let case = dir.path().join("front.toml");
    std::fs::write(&case, text).unwrap();
    let out = dir.path().join("out");
    ok(emps(&["run", s(&case), "-o", s(&out), "--quiet"]));
    let csv = std::fs::read_to_string(out.join("instruments/front.csv")).unwrap();
    let mut lines = csv.lines();
    assert_eq!(lines.next().unwrap(), "time [s],front [m],distance [m],depth [m]");
    let rows: Vec<Vec<f64>> = lines.map(|l| l.split(',').map(|v| v.parse().unwrap()).collect()).collect();
    assert!((rows[0][1] - 0.1).abs() < 1e-9 && (rows[0][2] - 0.095).abs() < 1e-9, "{:?}", rows[0]);
    for w in rows.windows(2) {
        assert!(w[1][1] > w[0][1] - 0.005, "the front went back: {:?} then {:?}", w[0], w[1]);
    }
    // Mean speed from t = 0.1 s to 0.2 s, against sqrt(g H) with H = 0.1 m.
    let at = |t: f64| rows.iter().find(|r| r[0] >= t - 1e-9).unwrap()[1];
    let speed = (at(0.2) - at(0.1)) / 0.1 / (9.81f64 * 0.1).sqrt();
    eprintln!("front at t = 0.1 s {:.3} m, 0.2 s {:.3} m: speed {speed:.2} sqrt(g H)", at(0.1), at(0.2));
    assert!(speed > 1.0 && speed < 2.0, "front speed {speed} sqrt(g H)");
}
