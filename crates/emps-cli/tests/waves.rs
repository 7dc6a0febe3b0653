//! Wave makers and damping zones end to end: bad paddles refused with their line and field, a
//! piston's regular wave against first-order theory, a solitary wave against its sech^2 shape,
//! and bitwise resume with a paddle.

use std::path::{Path, PathBuf};
mod common;

use common::{emps, ok, s};

/// A flume eight spacings wide and periodic across (a 2D flume): water `depth` deep from
/// x = 0.08 m to `length`, a plate at x = 0.05 to 0.08 m, `paddle` the rest of the [[paddle]]
/// section, `extra` more sections.
fn flume(dir: &Path, spacing: f64, length: f64, depth: f64, end_time: f64, paddle: &str, extra: &str) -> PathBuf {
    let text = format!(
        r#"[simulation]
spacing = {spacing}
end_time = {end_time}
max_speed = {u}

[output]
interval = 0.5
checkpoint_interval = 0

[tank]
min = [0.0, 0.0, 0.0]
max = [{length}, {w}, {top}]
periodic = ["y"]

[[fluid]]
min = [0.08, 0.0, 0.0]
max = [{length}, {w}, {depth}]

[[paddle]]
min = [0.05, 0.0, 0.0]
max = [0.08, {w}, {top}]
{paddle}
{extra}
"#,
        u = (9.81 * depth).sqrt(),
        w = 8.0 * spacing,
        top = depth * 1.5,
    );
    let p = dir.join("flume.toml");
    std::fs::write(&p, text).unwrap();
    p
}

#[test]
fn bad_paddles_are_refused_with_line_and_field() {
    let dir = tempfile::tempdir().unwrap();
    let regular = "type = \"piston\"\nwave = \"regular\"\nheight = 0.02\nperiod = 1.0";
    std::fs::write(dir.path().join("down.csv"), "time,stroke\n0,0\n0.5,0.01\n0.4,0.02\n").unwrap();
    std::fs::write(dir.path().join("words.csv"), "time,stroke\n0,0\n0.5,fast\n").unwrap();
    std::fs::write(dir.path().join("angle.csv"), "time,angle\n0,0\n1,5\n").unwrap();
    let cases: Vec<(String, &str, &str)> = vec![
        // The stroke of a 0.09 m wave in 0.1 m of water carries the plate past the tank's end wall.
        (regular.replace("height = 0.02", "height = 0.05").replace("period = 1.0", "period = 3.0"), "paddle[0].min", "leaves the tank"),
        (regular.replace("height = 0.02", "height = 0.09"), "paddle[0].height", "breaking"),
        (
            regular.replace("height = 0.02", "height = 0.005").replace("period = 1.0", "period = 0.2"),
            "paddle[0].period",
            "particle spacings",
        ),
        ("type = \"piston\"\nwave = \"jonswap\"\nhs = 0.02\ntp = 1.0\ngamma = -3.3".into(), "paddle[0].gamma", "at least 1"),
        ("type = \"piston\"\nwave = \"file\"\nfile = \"missing.csv\"".into(), "paddle[0].file", "cannot read"),
        ("type = \"piston\"\nwave = \"file\"\nfile = \"down.csv\"".into(), "paddle[0].file", "does not increase"),
        ("type = \"piston\"\nwave = \"file\"\nfile = \"words.csv\"".into(), "paddle[0].file", "'fast' is not a number"),
        ("type = \"piston\"\nwave = \"file\"\nfile = \"angle.csv\"".into(), "paddle[0].file", "not angle"),
        ("type = \"flap\"\nwave = \"solitary\"\nheight = 0.02".into(), "paddle[0].wave", "needs a piston"),
        ("type = \"wedge\"\nwave = \"regular\"\nheight = 0.02\nperiod = 1.0".into(), "paddle[0].type", "not \"piston\" or \"flap\""),
        ("type = \"piston\"\nwave = \"regular\"\nheight = 0.02".into(), "paddle[0].period", "needs period"),
        (format!("{regular}\ndirection = \"up\""), "paddle[0].direction", "not one of"),
    ];
    for (paddle, path, what) in cases {
        let case = flume(dir.path(), 0.01, 1.0, 0.1, 1.0, &paddle, "");
        let text = std::fs::read_to_string(&case).unwrap();
        let key = path.rsplit('.').next().unwrap();
        let section = text.lines().position(|l| l.trim() == "[[paddle]]").unwrap();
        let line = text.lines().skip(section).position(|l| l.trim_start().starts_with(&format!("{key} ="))).map(|n| n + section + 1);
        let out = emps(&["check", s(&case)]);
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success(), "accepted: {paddle}");
        assert!(err.contains(path) && err.contains(what), "'{err}' should name {path} and say {what}");
        // A key not written out is placed at its section's header.
        let line = format!(":{}:", line.unwrap_or(section + 1));
        assert!(err.contains(&line), "'{err}' should name line {line}");
    }
    // A damping zone of no length, and a negative strength.
    for (zone, path) in [
        ("start = [1.0, 0, 0]\nend = [1.0, 0, 0]", "damping[0].end"),
        ("start = [0.5, 0, 0]\nend = [1.0, 0, 0]\nstrength = -1", "damping[0].strength"),
    ] {
        let case = flume(dir.path(), 0.01, 1.0, 0.1, 1.0, regular, &format!("[[damping]]\n{zone}"));
        let out = emps(&["check", s(&case)]);
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success() && err.contains(path), "{err}");
    }
    // A good one is accepted and described.
    let case = flume(dir.path(), 0.01, 1.0, 0.1, 1.0, regular, "[[damping]]\nstart = [0.5, 0, 0]\nend = [1.0, 0, 0]");
    let out = ok(emps(&["check", s(&case)]));
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(text.contains("paddle 0:") && text.contains("\"stroke_m\"") && text.contains("damping zone 0"), "{text}");
}

/// The waves of `gauge` over [from, to]: (mean height, mean period) by zero up-crossing.
fn crossed(run: &Path, gauge: &str, from: f64, to: f64) -> (f64, f64, usize) {
    let text = std::fs::read_to_string(run.join("instruments").join(format!("{gauge}.csv"))).unwrap();
    let (mut t, mut z) = (Vec::new(), Vec::new());
    for l in text.lines().skip(1) {
        let v: Vec<f64> = l.split(',').map(|x| x.parse().unwrap()).collect();
        if v[0] >= from && v[0] <= to {
            t.push(v[0]);
            z.push(v[1]);
        }
    }
    let w = emps_solver::waves::zero_crossing(&t, &z);
    let n = w.len().max(1) as f64;
    (w.iter().map(|w| w.height).sum::<f64>() / n, w.iter().map(|w| w.period).sum::<f64>() / n, w.len())
}

const COARSE: &str = "type = \"piston\"\nwave = \"regular\"\nheight = 0.02\nperiod = 0.8";
const GAUGES: &str = "[[damping]]\nstart = [0.8, 0, 0]\nend = [1.2, 0, 0]\n[[gauge]]\nname = \"near\"\nposition = [0.3, 0.01]\ninterval = 0.01\n[[gauge]]\nname = \"far\"\nposition = [0.45, 0.01]\ninterval = 0.01\n[[load]]\nname = \"paddle\"\npaddle = 0\ninterval = 0.01\n";

#[test]
fn a_piston_follows_its_stroke_and_makes_waves_of_its_period() {
    use emps_solver::waves::{Maker, Sines};
    let dir = tempfile::tempdir().unwrap();
    // 0.1 m deep, T = 0.8 s: L = 0.71 m, kd = 0.89; coarse (2 particles per wave height), so the
    // height is only bounded here; docs/waves.md has the resolved runs.
    let case = flume(dir.path(), 0.01, 1.2, 0.1, 4.0, COARSE, GAUGES);
    let out = dir.path().join("o");
    ok(emps(&["run", s(&case), "-o", s(&out), "--quiet"]));
    // The plate is where the stroke puts it at every snapshot (Float32 positions).
    let stroke = Sines::regular(Maker::Piston, 0.02, 0.8, 0.1, 9.81, 1.6);
    let series = emps_io::vtu_read::read_pvd(&out.join("particles.pvd")).unwrap();
    assert!(series.len() >= 6);
    for (time, _, file) in series.iter().filter(|(_, part, _)| *part == 0) {
        let v = emps_io::vtu_read::read_vtu(&out.join(file)).unwrap();
        let (kind, group) = (v.array("kind").unwrap(), v.array("group").unwrap());
        let xs: Vec<f64> =
            (0..v.points.len()).filter(|&i| kind.values[i] != 0.0 && group.values[i] == 1.0).map(|i| v.points[i][0]).collect();
        assert_eq!(xs.len(), 3 * 8 * 15, "the plate's particles at t = {time}");
        let mean = xs.iter().sum::<f64>() / xs.len() as f64;
        assert!((mean - (0.065 + stroke.stroke(*time))).abs() < 2e-6, "t = {time}: plate at {mean}, stroke {}", stroke.stroke(*time));
    }
    // After the ramp (2 T) and the travel to the gauge 0.42 L away, the waves have the paddle's
    // period; at this resolution (2 spacings per height) they have about 0.7 of the target
    // height there.
    let (h, t, n) = crossed(&out, "near", 1.5, 4.0);
    assert!(n >= 2 && (t / 0.8 - 1.0).abs() < 0.05, "{n} waves of period {t}");
    assert!(h > 0.5 * 0.02 && h < 1.2 * 0.02, "height {h} m against 0.02 m");
    // `emps waves` reads the same from the run's folder.
    let report = dir.path().join("waves.json");
    ok(emps(&["waves", s(&out), "--from", "1.5", "--pair", "near,far", "-o", s(&report)]));
    let r: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&report).unwrap()).unwrap();
    assert_eq!(r["gauges"][0]["waves"].as_u64().unwrap() as usize, n);
    assert!((r["gauges"][0]["mean_height_m"].as_f64().unwrap() - h).abs() < 1e-12);
    assert!(r["reflection"]["coefficient"].as_f64().unwrap().is_finite());
    // The load on the paddle: the water pushes it back (-x) on average.
    let load = std::fs::read_to_string(out.join("instruments/paddle.csv")).unwrap();
    let fx: Vec<f64> = load.lines().skip(1).map(|l| l.split(',').nth(1).unwrap().parse().unwrap()).collect();
    assert!(fx.iter().sum::<f64>() / (fx.len() as f64) < 0.0);
    let summary: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(out.join("summary.json")).unwrap()).unwrap();
    assert_eq!(summary["paddles"][0]["wave"], "regular");
    assert!((summary["paddles"][0]["stroke_m"].as_f64().unwrap() - 2.0 * stroke.amplitude[0]).abs() < 1e-12);
}

#[test]
fn a_run_with_a_flap_resumes_bitwise() {
    let dir = tempfile::tempdir().unwrap();
    let flap = "type = \"flap\"\nwave = \"regular\"\nheight = 0.02\nperiod = 0.8\nramp = 0.4";
    let case = flume(dir.path(), 0.01, 0.6, 0.1, 0.6, flap, "[[gauge]]\nname = \"g\"\nposition = [0.3, 0.01]\n[[pressure_sensor]]\nname = \"s\"\nposition = [0.08, 0.01, 0.05]\npaddle = 0\nestimator = \"fluid\"\n")
        .to_path_buf();
    let text = std::fs::read_to_string(&case)
        .unwrap()
        .replace("checkpoint_interval = 0", "checkpoint_interval = 0.3")
        .replace("interval = 0.5", "interval = 0.1")
        .replace("max_speed =", "wall_slip = \"free\"\nmax_speed =");
    std::fs::write(&case, text).unwrap();
    let (whole, part) = (dir.path().join("whole"), dir.path().join("part"));
    ok(emps(&["run", s(&case), "-o", s(&whole), "--quiet"]));
    ok(emps(&["run", s(&case), "-o", s(&part), "--end-time", "0.3", "--quiet"]));
    ok(emps(&["run", s(&case), "--resume", s(&part), "--quiet"]));
    for f in ["checkpoint.bin", "log.csv", "instruments/g.csv", "instruments/s.csv", "snapshots/particles_00006.vtu"] {
        assert!(std::fs::read(whole.join(f)).unwrap() == std::fs::read(part.join(f)).unwrap(), "{f} differs");
    }
    // The flap's top has moved (it turns), its bottom stays on the hinge.
    let v = emps_io::vtu_read::read_vtu(&whole.join("snapshots/particles_00003.vtu")).unwrap();
    let (kind, group) = (v.array("kind").unwrap(), v.array("group").unwrap());
    let plate: Vec<[f64; 3]> =
        (0..v.points.len()).filter(|&i| kind.values[i] != 0.0 && group.values[i] == 1.0).map(|i| v.points[i]).collect();
    let (low, high): (Vec<_>, Vec<_>) = plate.iter().partition(|p| p[2] < 0.02);
    let mean_x = |ps: &[&[f64; 3]]| ps.iter().map(|p| p[0]).sum::<f64>() / ps.len() as f64;
    assert!((mean_x(&low) - 0.065).abs() < 2e-3 && (mean_x(&high) - 0.065).abs() > 3e-3, "{} {}", mean_x(&low), mean_x(&high));
    // Resuming with another paddle is refused.
    let other = std::fs::read_to_string(&case).unwrap().replace("period = 0.8", "period = 0.9");
    std::fs::write(&case, other).unwrap();
    let out = emps(&["run", s(&case), "--resume", s(&part), "--quiet"]);
    assert!(!out.status.success() && String::from_utf8_lossy(&out.stderr).contains("paddles differ"));
}

/// A tank 0.3 m long and 0.08 m wide (8 spacings), periodic across its width, `fluid` the
/// [[fluid]] block's y range.
fn periodic_tank(dir: &Path, name: &str, fluid: (f64, f64), extra: &str) -> PathBuf {
    let text = format!(
        r#"[simulation]
spacing = 0.01
end_time = 0.4

[output]
interval = 0.1
checkpoint_interval = 0

[tank]
min = [0.0, 0.0, 0.0]
max = [0.3, 0.08, 0.2]
periodic = ["y"]

[[fluid]]
min = [0.0, {}, 0.0]
max = [0.3, {}, 0.1]
{extra}
"#,
        fluid.0, fluid.1
    );
    let p = dir.join(name);
    std::fs::write(&p, text).unwrap();
    p
}

#[test]
fn a_periodic_tank_has_no_seam() {
    let dir = tempfile::tempdir().unwrap();
    // Still water: a gauge on the seam reads what one in the middle reads; nothing is lost; the
    // tank has no side walls.
    let gauges = "[[gauge]]\nname = \"seam\"\nposition = [0.15, 0.0]\ninterval = 0.02\n[[gauge]]\nname = \"middle\"\nposition = [0.15, 0.04]\ninterval = 0.02\n";
    let case = periodic_tank(dir.path(), "still.toml", (0.0, 0.08), gauges);
    let (a, b) = (dir.path().join("t1"), dir.path().join("t2"));
    ok(emps(&["run", s(&case), "-o", s(&a), "--threads", "1", "--quiet"]));
    ok(emps(&["run", s(&case), "-o", s(&b), "--threads", "2", "--quiet"]));
    for f in ["checkpoint.bin", "log.csv", "snapshots/particles_00004.vtu"] {
        assert!(std::fs::read(a.join(f)).unwrap() == std::fs::read(b.join(f)).unwrap(), "{f} differs between 1 and 2 threads");
    }
    let summary: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(a.join("summary.json")).unwrap()).unwrap();
    assert_eq!(summary["particles_out"]["fluid"], 0);
    // 30 x 8 x 10 fluid; walls only under the water and at the two ends.
    assert_eq!(summary["particles_initial"]["fluid"], 2400);
    let walls = summary["particles_initial"]["wall"].as_u64().unwrap() + summary["particles_initial"]["dummy"].as_u64().unwrap();
    assert_eq!(walls, 8 * (38 * 4 + 2 * 4 * 20), "a floor 38 columns long and two end walls 20 high, 8 wide, 4 layers each");
    let level = |g: &str| {
        let text = std::fs::read_to_string(a.join(format!("instruments/{g}.csv"))).unwrap();
        let v: Vec<f64> = text.lines().skip(1).map(|l| l.split(',').nth(1).unwrap().parse().unwrap()).collect();
        v[v.len() / 2..].iter().sum::<f64>() / (v.len() - v.len() / 2) as f64
    };
    assert!((level("seam") - level("middle")).abs() < 0.0025, "seam {} middle {}", level("seam"), level("middle"));
    // A slab of water across half the width spreads both ways, across the seam too, and stays
    // in the period [0, 0.08) with nothing lost and its mean y where it started.
    let case = periodic_tank(dir.path(), "slab.toml", (0.02, 0.06), "");
    let out = dir.path().join("slab");
    ok(emps(&["run", s(&case), "-o", s(&out), "--quiet"]));
    let v = emps_io::vtu_read::read_vtu(&out.join("snapshots/particles_00004.vtu")).unwrap();
    let kind = v.array("kind").unwrap();
    let ys: Vec<f64> = (0..v.points.len()).filter(|&i| kind.values[i] == 0.0).map(|i| v.points[i][1]).collect();
    assert_eq!(ys.len(), 30 * 4 * 10);
    assert!(ys.iter().all(|&y| (0.0..0.08).contains(&y)), "positions stay in the period");
    let across = ys.iter().filter(|&&y| !(0.005..0.075).contains(&y)).count();
    assert!(across > 30, "{across} particles reached the seam");
    // Mean y about the slab's centre, counting positions on the circle.
    let (c, sn) = ys.iter().fold((0.0, 0.0), |acc, &y| {
        let a = 2.0 * std::f64::consts::PI * y / 0.08;
        (acc.0 + a.cos(), acc.1 + a.sin())
    });
    let mean = (sn.atan2(c) / (2.0 * std::f64::consts::PI) * 0.08).rem_euclid(0.08);
    assert!((mean - 0.04).abs() < 0.004, "mean y {mean}");
    // Too narrow a periodic tank, and a body in one, are refused with the field.
    let narrow =
        std::fs::read_to_string(periodic_tank(dir.path(), "n.toml", (0.0, 0.04), "")).unwrap().replace("0.3, 0.08, 0.2", "0.3, 0.04, 0.2");
    std::fs::write(dir.path().join("n.toml"), narrow).unwrap();
    let out = emps(&["check", s(&dir.path().join("n.toml"))]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && err.contains("tank.periodic") && err.contains("three search reaches"), "{err}");
}

#[test]
fn a_slope_is_a_plane_of_wall_layers_under_the_water() {
    let dir = tempfile::tempdir().unwrap();
    let case = periodic_tank(dir.path(), "beach.toml", (0.0, 0.08), "[[slope]]\ntoe = 0.1\ngradient = 0.5\ncrest = 0.08\n").to_path_buf();
    let text = std::fs::read_to_string(&case).unwrap().replace("end_time = 0.4", "end_time = 0.01");
    std::fs::write(&case, text).unwrap();
    let out = dir.path().join("o");
    ok(emps(&["run", s(&case), "-o", s(&out), "--quiet"]));
    let plane = |x: f64| (0.5 * (x - 0.1)).clamp(0.0, 0.08);
    // The water starts above the plane; the boundary holds wall particles just under it, along
    // its whole length.
    let water = emps_io::vtu_read::read_vtu(&out.join("snapshots/particles_00000.vtu")).unwrap();
    let kind = water.array("kind").unwrap();
    for (i, p) in water.points.iter().enumerate() {
        if kind.values[i] == 0.0 {
            assert!(p[2] > plane(p[0]), "fluid at {p:?} under the slope");
        }
    }
    let walls = emps_io::vtu_read::read_vtu(&out.join("snapshots/boundary.vtu")).unwrap();
    let kind = walls.array("kind").unwrap();
    for col in 0..18 {
        let x = 0.125 + 0.01 * col as f64;
        let top = (0..walls.points.len())
            .filter(|&i| kind.values[i] == 1.0 && (walls.points[i][0] - x).abs() < 0.004 && walls.points[i][1] > 0.0)
            .map(|i| walls.points[i][2])
            .fold(f64::NEG_INFINITY, f64::max);
        assert!(top < plane(x) && top > plane(x) - 0.011, "column x = {x}: top wall at {top}, the plane at {}", plane(x));
    }
    // A bad gradient is refused with the field.
    let bad = std::fs::read_to_string(&case).unwrap().replace("gradient = 0.5", "gradient = -1");
    std::fs::write(&case, bad).unwrap();
    let out = emps(&["check", s(&case)]);
    assert!(!out.status.success() && String::from_utf8_lossy(&out.stderr).contains("slope[0].gradient"));
}
