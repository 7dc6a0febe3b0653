//! Times mesh repair (weld, duplicates, edges, orientation) on a fine UV sphere or on an STL file.
//!
//! `cargo run --release -p emps-geometry --example repair_timing -- [FILE.stl] [--runs N]`
//!
//! Without a file: a closed sphere of radius 0.1 with 800 segments (638 400 triangles, the case of
//! issue 12). Prints each run's seconds and the minimum and median; measures, asserts nothing.

use std::time::Instant;

use emps_geometry::mesh::{repair, RepairOptions};
use emps_geometry::shapes::uv_sphere;
use emps_geometry::stl::parse_stl;
use glam::DVec3;

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let mut runs = 7;
    let mut file = None;
    let mut i = 0;
    while i < args.len() {
        if args[i] == "--runs" {
            runs = args.get(i + 1).and_then(|r| r.parse().ok()).unwrap_or_else(|| {
                eprintln!("--runs takes a whole number");
                std::process::exit(2)
            });
            i += 2;
        } else {
            file = Some(args[i].clone());
            i += 1;
        }
    }
    let soup = match &file {
        Some(path) => {
            let bytes = std::fs::read(path).unwrap_or_else(|e| {
                eprintln!("{path}: {e}");
                std::process::exit(2)
            });
            let stl = parse_stl(&bytes).unwrap_or_else(|e| {
                eprintln!("{path}: {e}");
                std::process::exit(2)
            });
            stl.triangles
        }
        None => uv_sphere(DVec3::ZERO, 0.1, 800),
    };
    let mut seconds = Vec::new();
    let mut report = None;
    for _ in 0..runs.max(1) {
        let t = Instant::now();
        let (mesh, r) = repair(&soup, RepairOptions::default());
        seconds.push(t.elapsed().as_secs_f64());
        std::hint::black_box(&mesh);
        report = Some(r);
    }
    let r = report.unwrap();
    println!(
        "{} triangles, {} vertices, {} bodies, watertight {}, threads {}",
        r.input_triangles,
        r.vertices,
        r.bodies,
        r.watertight,
        rayon::current_num_threads()
    );
    println!("runs (s): {}", seconds.iter().map(|s| format!("{s:.4}")).collect::<Vec<_>>().join(" "));
    let mut sorted = seconds.clone();
    sorted.sort_by(f64::total_cmp);
    println!("min {:.4} s, median {:.4} s", sorted[0], sorted[sorted.len() / 2]);
}
