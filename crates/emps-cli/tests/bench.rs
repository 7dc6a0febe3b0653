//! `emps bench` with density diffusion and the packing correction: each option is timed on the
//! benchmark, its arrays are counted in the bytes per particle, and bad values are refused
//! naming the flag.

mod common;

use common::{emps, ok};

fn bench_json(extra: &[&str]) -> serde_json::Value {
    let mut args = vec!["bench", "--steps", "3", "--spacing", "0.01", "--threads", "1", "--json"];
    args.extend_from_slice(extra);
    serde_json::from_slice(&ok(emps(&args)).stdout).unwrap()
}

#[test]
fn the_benchmark_times_density_diffusion_and_counts_its_offsets() {
    let (off, on) = (bench_json(&["--density-diffusion", "0"]), bench_json(&[]));
    assert_eq!(off["density_diffusion"], 0.0);
    // On by default, as in a case file.
    assert_eq!(on["density_diffusion"], 0.1);
    assert_eq!(off["particles"], on["particles"]);
    // One f64 offset a particle.
    let extra = on["bytes_per_particle"].as_f64().unwrap() - off["bytes_per_particle"].as_f64().unwrap();
    assert!((8.0..8.5).contains(&extra), "offsets add {extra} bytes per particle");

    for (value, says) in [
        ("2", "--density-diffusion: density_diffusion must be within 0 to 1, got 2"),
        ("-0.1", "--density-diffusion: density_diffusion must be within 0 to 1"),
    ] {
        let out = emps(&["bench", "--steps", "3", "--spacing", "0.01", &format!("--density-diffusion={value}")]);
        assert_eq!(out.status.code(), Some(1), "{value}");
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(err.contains(says), "{value}: {err}");
    }
}

#[test]
fn the_benchmark_times_the_packing_correction_and_counts_its_sums() {
    let (off, on, averaged) = (bench_json(&["--packing-correction", "0"]), bench_json(&["--packing-time", "0"]), bench_json(&[]));
    assert_eq!(off["packing_correction"], 0.0);
    // On by default, as in a case file, with the running average over 3 s.
    assert_eq!(averaged["packing_correction"], 0.08);
    assert_eq!(averaged["packing_time"], 3.0);
    assert_eq!(off["particles"], on["particles"]);
    // Three 16-bit integers a particle.
    let bytes = |j: &serde_json::Value| j["bytes_per_particle"].as_f64().unwrap();
    let extra = bytes(&on) - bytes(&off);
    assert!((6.0..6.3).contains(&extra), "the sums add {extra} bytes per particle");
    // The step's own mean, with density diffusion, stays within issue 12's 133 bytes per
    // particle; the running averages are three f32 a particle more.
    assert!(bytes(&on) <= 133.0, "{}", on["bytes_per_particle"]);
    let extra = bytes(&averaged) - bytes(&on);
    assert!((12.0..12.5).contains(&extra), "the averages add {extra} bytes per particle");
    let out = emps(&["bench", "--steps", "3", "--spacing", "0.01", "--packing-correction=1.5"]);
    assert_eq!(out.status.code(), Some(1));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("--packing-correction: packing_correction must be within 0 to 1, got 1.5"), "{err}");
    let out = emps(&["bench", "--steps", "3", "--spacing", "0.01", "--packing-time=-1"]);
    assert_eq!(out.status.code(), Some(1));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("--packing-time: packing_time must be within 0 to infinity seconds"), "{err}");
}
