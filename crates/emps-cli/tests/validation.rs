//! Long validation runs against experiments, opt-in (`cargo test --release -p emps-cli --test
//! validation -- --ignored --nocapture`; about two minutes on 2 cores for the 10 mm case, set
//! `EMPS_LOBOVSKY_CASE=cases/lobovsky_h300_5mm.toml` for the 5 mm one, about 40 minutes). The
//! measured figures are in docs/validation.md.

use std::path::{Path, PathBuf};
use std::process::Command;

fn shared(name: &str) -> Option<PathBuf> {
    let p = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../../shared/validation").join(name);
    p.exists().then_some(p)
}

/// (first column, second column) of a CSV with a header, or of the rows whose first column is `key`.
fn columns(path: &Path, key: Option<&str>, a: usize, b: usize) -> Vec<(f64, f64)> {
    std::fs::read_to_string(path)
        .unwrap()
        .lines()
        .skip(1)
        .filter_map(|l| {
            let v: Vec<&str> = l.split(',').collect();
            if key.is_some_and(|k| v[0] != k) {
                return None;
            }
            Some((v.get(a)?.trim().parse().ok()?, v.get(b)?.trim().parse().ok()?))
        })
        .collect()
}

fn mean_in(s: &[(f64, f64)], from: f64, to: f64) -> f64 {
    let v: Vec<f64> = s.iter().filter(|(t, _)| *t >= from && *t < to).map(|(_, p)| *p).collect();
    v.iter().sum::<f64>() / v.len().max(1) as f64
}

/// Lobovsky et al. 2014, H = 300 mm: the four sensors on the downstream wall, in t* = t sqrt(g / H)
/// and p* = p / (rho g H). Asserts the impact time of sensor 2 within 5 % of the experiment's
/// median; prints the peak against the 2.5-97.5 % band and the quasi-static part (t* = 3 to 6)
/// against the median, and the sensor's noise there.
#[test]
#[ignore = "long validation run (minutes); see the module docs"]
fn lobovsky_2014_downstream_wall_pressures() {
    let (Some(median), Some(others)) =
        (shared("lobovsky2014_H300_sensor2_percentiles.csv"), shared("lobovsky2014_H300_sensors134_digitised.csv"))
    else {
        eprintln!("skipped: ../shared/validation is absent");
        return;
    };
    let case = std::env::var("EMPS_LOBOVSKY_CASE").unwrap_or_else(|_| "cases/lobovsky_h300_10mm.toml".into());
    let case = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../..").join(case);
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("run");
    let r = Command::new(env!("CARGO_BIN_EXE_emps"))
        .args(["run", case.to_str().unwrap(), "-o", out.to_str().unwrap(), "--quiet"])
        .output()
        .unwrap();
    assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stderr));
    let (h, g, rho): (f64, f64, f64) = (0.3, 9.81, 1000.0);
    let (ts, ps) = ((g / h).sqrt(), rho * g * h);
    let sensor = |n: &str| -> Vec<(f64, f64)> {
        columns(&out.join(format!("instruments/{n}.csv")), None, 0, 1).into_iter().map(|(t, p)| (t * ts, p / ps)).collect()
    };
    let med = columns(&median, None, 0, 2);
    let (lo, hi) = (columns(&median, None, 0, 1), columns(&median, None, 0, 3));
    let first_above = |s: &[(f64, f64)], v: f64| s.iter().find(|(_, p)| *p > v).map(|(t, _)| *t).unwrap_or(f64::NAN);
    let s2 = sensor("sensor2");
    let (t_sim, t_exp) = (first_above(&s2, 0.3), first_above(&med, 0.3));
    let peak = s2.iter().map(|(_, p)| *p).fold(0.0, f64::max);
    let band = |s: &[(f64, f64)]| s.iter().filter(|(t, _)| (2.4..2.9).contains(t)).map(|(_, p)| *p).fold(0.0, f64::max);
    eprintln!(
        "sensor 2: impact (p* > 0.3) at t* = {t_sim:.3}, experiment {t_exp:.3}; peak p* = {peak:.2}, experiment band {:.2} to {:.2}",
        band(&lo),
        band(&hi)
    );
    for (a, b) in [(2.5, 3.0), (3.0, 4.0), (4.0, 5.0), (5.0, 6.0), (6.0, 7.0)] {
        eprintln!("  t* {a} to {b}: mean p* {:.3}, experiment median {:.3}", mean_in(&s2, a, b), mean_in(&med, a, b));
    }
    // Noise: the standard deviation of the sensor about its own 0.25 t* bin means, t* = 3 to 6.
    let bins: Vec<f64> = (0..12).map(|k| mean_in(&s2, 3.0 + 0.25 * k as f64, 3.25 + 0.25 * k as f64)).collect();
    let dev: Vec<f64> = s2.iter().filter(|(t, _)| (3.0..6.0).contains(t)).map(|(t, p)| p - bins[((t - 3.0) / 0.25) as usize]).collect();
    let sd = (dev.iter().map(|d| d * d).sum::<f64>() / dev.len() as f64).sqrt();
    eprintln!("  noise t* = 3 to 6: standard deviation {sd:.3} p* ({:.0} Pa)", sd * ps);
    for n in ["sensor1", "sensor3", "sensor4"] {
        let e = columns(&others, Some(n), 2, 3);
        eprintln!("{n}: mean p* over t* = 3 to 6 {:.3}, experiment {:.3}", mean_in(&sensor(n), 3.0, 6.0), mean_in(&e, 3.0, 6.0));
    }
    assert!((t_sim - t_exp).abs() < 0.05 * t_exp, "impact at t* = {t_sim} against {t_exp}");
}
