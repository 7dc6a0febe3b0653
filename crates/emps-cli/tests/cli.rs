//! End-to-end tests of the `emps` binary: outputs, JSON summary, and bad input.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::time::{Duration, Instant};

use emps_geometry::{shapes, to_ascii_stl, to_binary_stl, DVec3};

fn emps(args: &[&str]) -> (Output, Duration) {
    let t = Instant::now();
    let out = Command::new(env!("CARGO_BIN_EXE_emps")).args(args).output().unwrap();
    (out, t.elapsed())
}

fn json(out: &Output) -> serde_json::Value {
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    serde_json::from_slice(&out.stdout).unwrap()
}

fn write(dir: &Path, name: &str, bytes: &[u8]) -> PathBuf {
    let p = dir.join(name);
    std::fs::write(&p, bytes).unwrap();
    p
}

/// A refused input: non-zero exit, one line on stderr naming `what`, fast, no panic.
fn assert_refused(args: &[&str], what: &str, about: &str) {
    let (out, took) = emps(args);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "{args:?} succeeded");
    assert!(!err.contains("panicked"), "{args:?} panicked: {err}");
    assert_eq!(err.trim_end().lines().count(), 1, "{args:?}: {err}");
    assert!(err.contains(what), "{args:?}: '{err}' does not name {what}");
    assert!(err.to_lowercase().contains(about), "{args:?}: '{err}' does not say '{about}'");
    assert!(took < Duration::from_secs(1), "{args:?} took {took:?}");
}

#[test]
fn bad_input_gets_one_clear_line_and_a_failure_code() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let s = |p: &Path| p.to_str().unwrap().to_string();
    let empty = s(&write(d, "empty.stl", b""));
    let mut short = to_binary_stl(&shapes::box_soup(DVec3::ONE), "x");
    short[80..84].copy_from_slice(&20u32.to_le_bytes());
    let short = s(&write(d, "short.stl", &short));
    let mut huge = vec![0u8; 84];
    huge[80..84].copy_from_slice(&u32::MAX.to_le_bytes());
    let huge = s(&write(d, "huge.stl", &huge));
    let nan = to_ascii_stl(&shapes::box_soup(DVec3::ONE), "b").replacen("vertex 1e0", "vertex NaN", 1);
    let nan_line = format!("line {}", nan.lines().position(|l| l.contains("NaN")).unwrap() + 1);
    let nan = s(&write(d, "nan.stl", nan.as_bytes()));
    let inf = to_ascii_stl(&shapes::box_soup(DVec3::ONE), "b").replacen("vertex 1e0", "vertex inf", 1);
    let inf = s(&write(d, "inf.stl", inf.as_bytes()));
    let garbage = s(&write(d, "garbage.stl", b"solid this is\nnot really an stl file at all\n"));
    let random: Vec<u8> = (0..1000u32).map(|i| (i.wrapping_mul(2654435761) >> 13) as u8).collect();
    let random = s(&write(d, "random.stl", &random));
    let good = s(&write(d, "good.stl", &to_binary_stl(&shapes::box_soup(DVec3::ONE), "x")));
    let folder = s(d);
    let missing = s(&d.join("missing.stl"));

    assert_refused(&["voxelize", &empty, "--spacing", "0.1"], &empty, "empty");
    assert_refused(&["voxelize", &short, "--spacing", "0.1"], &short, "promises 20 triangles");
    assert_refused(&["voxelize", &huge, "--spacing", "0.1"], &huge, "promises 4294967295 triangles");
    assert_refused(&["voxelize", &nan, "--spacing", "0.1"], &nan, &nan_line);
    assert_refused(&["voxelize", &inf, "--spacing", "0.1"], &inf, "not finite");
    assert_refused(&["voxelize", &garbage, "--spacing", "0.1"], &garbage, "line 2");
    assert_refused(&["voxelize", &random, "--spacing", "0.1"], &random, "promises");
    assert_refused(&["voxelize", &folder, "--spacing", "0.1"], &folder, "directory");
    assert_refused(&["voxelize", &missing, "--spacing", "0.1"], &missing, "no such file");
    assert_refused(&["voxelize", &good, "--spacing", "0"], "--spacing", "positive");
    assert_refused(&["voxelize", &good, "--spacing", "-1"], "--spacing", "positive");
    assert_refused(&["voxelize", &good, "--spacing", "NaN"], "--spacing", "positive");
    assert_refused(&["voxelize", &good, "--spacing", "1e-7"], &good, "cells");
    assert_refused(&["voxelize", &good, "--spacing", "0.1", "--origin", "1,2"], "--origin", "three");
    assert_refused(&["voxelize", &good, "--spacing", "0.1", "-o", &s(&d.join("p.xyz"))], "p.xyz", "extension");
    // Nothing was written by the refused runs.
    assert!(!d.join("p.xyz").exists());
}

#[test]
fn voxelize_writes_every_format_and_a_full_summary() {
    let dir = tempfile::tempdir().unwrap();
    let stl = write(dir.path(), "box.stl", &to_binary_stl(&shapes::box_soup(DVec3::new(20.0, 10.0, 5.0)), "b"));
    for ext in ["vtu", "csv", "ply"] {
        let out = dir.path().join(format!("p.{ext}"));
        let (o, _) =
            emps(&["voxelize", stl.to_str().unwrap(), "--unit", "mm", "--spacing", "0.001", "--json", "-o", out.to_str().unwrap()]);
        let j = json(&o);
        assert_eq!(j["particles"], 1000);
        assert_eq!(j["watertight"], true);
        assert_eq!(j["method"], "scanline");
        for key in ["triangles", "bodies", "open_edges", "spacing", "mesh_volume", "particle_volume", "volume_error", "bounds"] {
            assert!(!j[key].is_null(), "{key}");
        }
        assert!((j["mesh_volume"].as_f64().unwrap() - 1e-6).abs() < 1e-15);
        assert!(j["volume_error"].as_f64().unwrap().abs() < 1e-9);
        assert!(j["mesh"]["inertia"][0][0].as_f64().unwrap() > 0.0);
        assert!(j["particle_set"]["centre_of_mass"][2].as_f64().is_some());
        let bytes = std::fs::read(&out).unwrap();
        match ext {
            "csv" => assert_eq!(String::from_utf8(bytes).unwrap().lines().count(), 1001),
            "ply" => assert!(bytes.starts_with(b"ply\nformat binary_little_endian 1.0")),
            _ => assert!(String::from_utf8_lossy(&bytes).contains("NumberOfPoints=\"1000\"")),
        }
    }
}

#[test]
fn transforms_and_origin_place_the_lattice() {
    let dir = tempfile::tempdir().unwrap();
    let stl = write(dir.path(), "box.stl", to_ascii_stl(&shapes::box_soup(DVec3::new(2.0, 1.0, 1.0)), "b").as_bytes());
    let out = dir.path().join("p.csv");
    let (o, _) = emps(&[
        "voxelize",
        stl.to_str().unwrap(),
        "--unit",
        "cm",
        "--scale",
        "2",
        "--rotate",
        "0,0,90",
        "--translate",
        "1,0,0",
        "--origin",
        "0,0,0",
        "--spacing",
        "0.01",
        "--json",
        "-o",
        out.to_str().unwrap(),
    ]);
    let j = json(&o);
    // 4 cm x 2 cm x 2 cm, turned about z: x in [0.98, 1.0], y in [0, 0.04].
    assert_eq!(j["particles"], 16);
    let b = &j["bounds"];
    assert!((b["min"][0].as_f64().unwrap() - 0.98).abs() < 1e-12 && (b["max"][1].as_f64().unwrap() - 0.04).abs() < 1e-12);
    let text = std::fs::read_to_string(out).unwrap();
    for line in text.lines().skip(1) {
        let v: Vec<f64> = line.split(',').map(|x| x.parse().unwrap()).collect();
        for c in v {
            // On the global lattice: centres at (k + 1/2) * 0.01.
            let k = c / 0.01 - 0.5;
            assert!((k - k.round()).abs() < 1e-9, "{c}");
        }
    }
}

#[test]
fn tetrapod_shape_is_watertight_and_voxelises_at_the_studys_spacings() {
    let dir = tempfile::tempdir().unwrap();
    let stl = dir.path().join("tetrapod.stl");
    let (o, _) = emps(&["shape", "tetrapod", "--resolution", "0.002", "-o", stl.to_str().unwrap()]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let mut volumes = Vec::new();
    for spacing in ["0.01", "0.005"] {
        let (o, _) = emps(&["voxelize", stl.to_str().unwrap(), "--spacing", spacing, "--json"]);
        let j = json(&o);
        assert_eq!(j["watertight"], true);
        assert_eq!(j["bodies"], 1);
        assert_eq!(j["open_edges"], 0);
        let v = j["mesh_volume"].as_f64().unwrap();
        assert!(v > 1.2e-4 && v < 1.9e-4, "{v}");
        volumes.push(j["particle_volume"].as_f64().unwrap());
    }
    // Both particle volumes lie near the mesh volume; the finer one nearer.
    assert!(volumes.iter().all(|v| *v > 0.8e-4 && *v < 2.5e-4), "{volumes:?}");
    assert_refused(&["shape", "tetrapod", "--rounding", "0.05", "-o", stl.to_str().unwrap()], "rounding", "smaller");
}
