//! `[[armour]]` end to end: tetrapods laid with random orientations, settled in air, then in the
//! water: armour.csv and the summary, the surfaces drawn where the blocks settled, resume and
//! thread counts bitwise, bad input refused with the line and field.

mod common;
use common::{emps, ok, s, shipped_case};
use std::path::{Path, PathBuf};

/// Two built-in tetrapods dropped into a 0.4 x 0.16 x 0.3 m tank with 0.1 m of water.
fn armour_case(dir: &Path, end_time: f64, armour_extra: &str) -> PathBuf {
    let text = format!(
        "[simulation]\nspacing = 0.01\nend_time = {end_time}\n\n[output]\ninterval = 0.02\ncheckpoint_interval = 0.02\n\n\
         [tank]\nmin = [0.0, 0.0, 0.0]\nmax = [0.4, 0.16, 0.3]\n\n[[fluid]]\nmin = [0.0, 0.0, 0.0]\nmax = [0.4, 0.16, 0.1]\n\n\
         [[armour]]\nname = \"tp\"\nshape = \"tetrapod\"\ndensity = 2300.0\ncount = 2\nmin = [0.05, 0.0, 0.15]\nmax = [0.35, 0.16, 0.3]\nseed = 3\n{armour_extra}\n"
    );
    let path = dir.join("armour.toml");
    std::fs::write(&path, text).unwrap();
    path
}

fn summary(dir: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(dir.join("summary.json")).unwrap()).unwrap()
}

#[test]
fn an_armour_layer_settles_in_air_then_rests_in_the_water() {
    let dir = tempfile::tempdir().unwrap();
    let case = armour_case(dir.path(), 0.06, "");
    let out = dir.path().join("out");
    ok(emps(&["run", s(&case), "-o", s(&out), "--quiet"]));
    let sm = summary(&out);
    let settle = &sm["settle"];
    assert_eq!(settle["settled"], true, "{settle}");
    assert!(settle["max_speed"].as_f64().unwrap() < 1e-3, "{settle}");
    let layer = &sm["armour"][0];
    assert_eq!(layer["layer"]["count"], 2);
    assert_eq!(layer["moved"], 0, "{layer}");
    // The built-in tetrapod: V = 156 cm^3, D_n = V^(1/3) = 5.4 cm.
    let dn = layer["layer"]["nominal_size"].as_f64().unwrap();
    assert!((dn - 0.0538).abs() < 0.001, "{dn}");
    // The blocks start the run on the floor, where they settled (tips about l0 / 2 above it, the
    // centre of mass below the drop region's bottom), not where they were dropped from.
    let bodies = &sm["bodies"];
    for b in bodies.as_array().unwrap() {
        let z = b["initial_position"][2].as_f64().unwrap();
        assert!(z < 0.06, "{}: starts at z = {z}", b["name"]);
    }
    assert_eq!(bodies[0]["name"], "tp_001");
    // armour.csv: a row per output, the header with the damage count.
    let csv = std::fs::read_to_string(out.join("armour.csv")).unwrap();
    let mut lines = csv.lines();
    assert_eq!(lines.next().unwrap(), "time,layer,blocks,moved,n_od,max_displacement,mean_displacement,max_rotation_degrees");
    let rows: Vec<Vec<f64>> = lines.map(|l| l.split(',').map(|v| v.parse().unwrap()).collect()).collect();
    assert_eq!(rows.len(), 4);
    assert_eq!(rows[0][5], 0.0);
    assert!(rows.iter().all(|r| r[3] == 0.0 && r[5] < 0.5 * dn));
    // The water was put around the settled blocks: the lattice points they cover are gone
    // (about their particle count, 159 each, more as they are off the lattice).
    let removed = sm["fluid_overlap_removed"].as_u64().unwrap();
    assert!((318..700).contains(&removed), "{removed}");
    // Each block's surface is drawn where it settled, not where it was dropped: the first
    // surface file's lowest point is on the floor (the particles' centres rest about l0 / 2
    // above it, the CAD surface reaches below them).
    for b in 0..2 {
        let surface = emps_io::vtu_read::read_vtu(&out.join(format!("snapshots/body{b}_00000.vtp"))).unwrap();
        let lowest = surface.points.iter().map(|p| p[2]).fold(f64::MAX, f64::min);
        assert!(lowest.abs() < 0.006, "body {b}: lowest surface point at z = {lowest}");
    }
    // The damage over time, drawn; a run without armour has none to draw.
    let png = dir.path().join("damage.png");
    ok(emps(&["plot", s(&out), "--armour", "-o", s(&png)]));
    assert!(std::fs::metadata(&png).unwrap().len() > 10_000);
    std::fs::remove_file(out.join("armour.csv")).unwrap();
    let r = emps(&["plot", s(&out), "--armour", "-o", s(&png)]);
    assert!(!r.status.success() && String::from_utf8_lossy(&r.stderr).contains("armour.csv"));
}

#[test]
fn an_armour_run_is_the_same_resumed_and_on_one_or_two_threads() {
    let dir = tempfile::tempdir().unwrap();
    let case = armour_case(dir.path(), 0.04, "");
    let (whole, part, one) = (dir.path().join("whole"), dir.path().join("part"), dir.path().join("one"));
    ok(emps(&["run", s(&case), "-o", s(&whole), "--quiet", "--threads", "2"]));
    ok(emps(&["run", s(&case), "-o", s(&one), "--quiet", "--threads", "1"]));
    ok(emps(&["run", s(&case), "-o", s(&part), "--quiet", "--end-time", "0.02"]));
    // The resumed run takes the blocks' rest from the folder's settled.json instead of settling
    // them again.
    let settled: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(part.join("settled.json")).unwrap()).unwrap();
    assert_eq!(settled["rest"].as_array().unwrap().len(), 2);
    ok(emps(&["run", s(&case), "--resume", s(&part), "--quiet"]));
    for f in ["armour.csv", "bodies.csv", "log.csv", "checkpoint.bin"] {
        let w = std::fs::read(whole.join(f)).unwrap();
        assert!(w == std::fs::read(part.join(f)).unwrap(), "{f} differs after the resume");
        assert!(w == std::fs::read(one.join(f)).unwrap(), "{f} differs on one thread");
    }
    // Another seed, another layer.
    let other = armour_case(dir.path(), 0.02, "").with_file_name("other.toml");
    std::fs::write(&other, std::fs::read_to_string(&case).unwrap().replace("seed = 3", "seed = 4")).unwrap();
    let o = dir.path().join("o");
    ok(emps(&["run", s(&other), "-o", s(&o), "--quiet"]));
    assert_ne!(summary(&o)["bodies"][0]["initial_position"], summary(&whole)["bodies"][0]["initial_position"]);
}

/// The error's one line: the case file, the line, the field and what was wrong.
fn refused(case: &Path, line: usize, field: &str, what: &str) {
    let out = emps(&["check", s(case)]);
    assert_eq!(out.status.code(), Some(1), "not refused: {}", String::from_utf8_lossy(&out.stdout));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains(&format!("armour.toml:{line}")), "no line {line}: {err}");
    assert!(err.contains(field) && err.contains(what), "{err}");
}

#[test]
fn bad_armour_is_refused_with_the_line_and_field() {
    let dir = tempfile::tempdir().unwrap();
    let edit = |from: &str, to: &str| {
        let case = armour_case(dir.path(), 0.02, "");
        std::fs::write(&case, std::fs::read_to_string(&case).unwrap().replace(from, to)).unwrap();
        case
    };
    refused(&edit("count = 2", "count = 0"), 21, "armour[0].count", "at least 1");
    refused(&edit("count = 2", "count = 40"), 21, "armour[0].count", "holds 2 block(s)");
    refused(&edit("min = [0.05, 0.0, 0.15]", "min = [-0.05, 0.0, 0.15]"), 22, "armour[0].min", "not inside the tank");
    refused(&edit("density = 2300.0", "density = -1.0"), 20, "armour[0].density", "positive");
    refused(&edit("shape = \"tetrapod\"", "shape = \"dolos\""), 19, "armour[0].shape", "unknown shape");
    // Dropped into the water's walls: the slope below the region reaches into it.
    let case = armour_case(dir.path(), 0.02, "\n[[slope]]\ntoe = 0.0\ngradient = 2.0");
    let out = emps(&["run", s(&case), "-o", s(&dir.path().join("x")), "--quiet"]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{err}");
    assert!(err.contains("armour.toml:22") && err.contains("comes within") && err.contains("tp_00"), "{err}");
    let settle = armour_case(dir.path(), 0.02, "\n[settle]\nmax_time = 0.0");
    let out = emps(&["check", s(&settle)]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && err.contains("settle.max_time") && err.contains("positive"), "{err}");
}

/// The shipped case, short: 8 of its 100 blocks, a settling phase cut at 0.3 s, 0.02 s of waves.
#[test]
fn the_shipped_armour_case_runs_short() {
    let dir = tempfile::tempdir().unwrap();
    let case = shipped_case(dir.path(), "tetrapod_armour_waves.toml", |t| {
        t.replace("end_time = 10.0", "end_time = 0.02")
            .replace("count = 100 ", "count = 8 ")
            .replace("max = [2.1, 0.3, 2.3]", "max = [2.1, 0.3, 0.7]")
            .replace("max_time = 6.0", "max_time = 0.1")
    });
    assert!(std::fs::read_to_string(&case).unwrap().contains("count = 8 "));
    let out = dir.path().join("out");
    let r = ok(emps(&["run", s(&case), "-o", s(&out), "--quiet"]));
    // Cut short, the blocks are still falling: the run says so and goes on.
    assert!(String::from_utf8_lossy(&r.stderr).contains("NOT settled"), "{}", String::from_utf8_lossy(&r.stderr));
    let sm = summary(&out);
    assert_eq!(sm["armour"][0]["layer"]["count"], 8);
    assert_eq!(sm["bodies"].as_array().unwrap().len(), 8);
    assert!(std::fs::read_to_string(out.join("instruments/g_toe.csv")).unwrap().lines().count() > 2);
}

/// Opt-in (`cargo test --release -p emps-cli --test armour -- --ignored --nocapture`, about 10
/// minutes on 2 cores): four tetrapods dropped onto a 1:1.5 slope and the floor, settled, then
/// 10 s in 0.15 m of still water (docs/armour.md), with the case file's defaults (the packing
/// correction's running average over 3 s among them). No block displaced; no creeping (the
/// largest displacement changes by less than l0 / 10 from t = 1 s to the end); from 5 s on the
/// fastest point of any block (its centre's speed plus its spin times 64 mm, the tetrapod's
/// reach) is below 1 mm/s at 95 % of the outputs at least, and below 2 mm/s at all of them (a
/// block rocks on its contacts now and then, by microns: docs/armour.md has the figures).
#[test]
#[ignore = "long run (minutes); see the doc comment"]
fn a_still_armour_layer_stays_at_rest_for_ten_seconds() {
    let late = still_layer("");
    assert!(late.len() >= 90, "{} outputs from 5 s", late.len());
    let below = late.iter().filter(|v| **v < 1e-3).count() as f64 / late.len() as f64;
    assert!(below >= 0.95, "{:.0} % of the outputs from 5 s below 1 mm/s", 100.0 * below);
    let largest = late.iter().cloned().fold(0.0, f64::max);
    assert!(largest < 2e-3, "a block's fastest point reached {largest} m/s after 5 s");
}

/// Runs the still layer with `extra` in `[simulation]`, asserts that no block is displaced and
/// none creeps, prints the jitter and gives the fastest point of any block at each output from
/// 5 s on (m/s).
fn still_layer(extra: &str) -> Vec<f64> {
    let dir = tempfile::tempdir().unwrap();
    let case = dir.path().join("armour.toml");
    std::fs::write(
        &case,
        format!(
            "[simulation]\nspacing = 0.01\nend_time = 10.0\n{extra}\n[output]\ninterval = 0.05\nsnapshots = false\n\n\
             [tank]\nmin = [0.0, 0.0, 0.0]\nmax = [0.6, 0.3, 0.4]\n\n[[fluid]]\nmin = [0.0, 0.0, 0.0]\nmax = [0.6, 0.3, 0.15]\n\n\
             [[slope]]\ntoe = 0.2\ngradient = 0.6667\ncrest = 0.25\n\n\
             [[armour]]\nshape = \"tetrapod\"\ndensity = 2300.0\ncount = 4\nmin = [0.3, 0.0, 0.28]\nmax = [0.6, 0.3, 0.45]\nseed = 5\n"
        ),
    )
    .unwrap();
    let out = dir.path().join("out");
    ok(emps(&["run", s(&case), "-o", s(&out), "--quiet"]));
    let csv = std::fs::read_to_string(out.join("armour.csv")).unwrap();
    let rows: Vec<Vec<f64>> = csv.lines().skip(1).map(|l| l.split(',').map(|v| v.parse().unwrap()).collect()).collect();
    assert!(rows.iter().all(|r| r[3] == 0.0), "a block was displaced");
    let at = |t: f64| rows.iter().min_by(|a, b| (a[0] - t).abs().total_cmp(&(b[0] - t).abs())).unwrap()[5];
    let creep = (at(10.0) - at(1.0)).abs();
    assert!(creep < 0.001, "the largest displacement changed by {creep} m from 1 s to 10 s");
    let bodies = std::fs::read_to_string(out.join("bodies.csv")).unwrap();
    let mut fastest: std::collections::BTreeMap<u64, f64> = Default::default();
    for l in bodies.lines().skip(1) {
        let v: Vec<&str> = l.split(',').collect();
        let n = |k: usize| v[k].parse::<f64>().unwrap();
        let speed = (n(10).powi(2) + n(11).powi(2) + n(12).powi(2)).sqrt() + 0.064 * (n(13).powi(2) + n(14).powi(2) + n(15).powi(2)).sqrt();
        let e = fastest.entry((n(0) * 1000.0).round() as u64).or_default();
        *e = e.max(speed);
    }
    let late: Vec<f64> = fastest.iter().filter(|(t, _)| **t >= 5000).map(|(_, v)| *v).collect();
    println!(
        "creep {creep:.2e} m; fastest point from 5 s: mean {:.2e} m/s, largest {:.2e} m/s, {:.0} % of the outputs below 1e-3 m/s",
        late.iter().sum::<f64>() / late.len() as f64,
        late.iter().cloned().fold(0.0, f64::max),
        100.0 * late.iter().filter(|v| **v < 1e-3).count() as f64 / late.len() as f64
    );
    late
}
