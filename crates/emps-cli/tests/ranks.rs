//! Split runs end to end (issue 10): the study's 10 mm case on 2 ranks writes the same bytes as
//! on one process (log, bodies, instruments, snapshots, checkpoint); checkpoints move between
//! rank counts; a rank count the tank cannot take is refused before anything is written.
//! `--ranks N` runs the ranks as threads; with the `mpi` feature and `mpirun` on the PATH the
//! same is checked over MPI.

mod common;

use std::path::{Path, PathBuf};

use common::{emps, ok, s, shipped_case};

/// The study's case at 10 mm with the gate lifted at 0.02 s instead of 1 s, so the surge has
/// pushed the block 2.4 cm by t = 0.2 s and 5 cm by t = 0.25 s; a gauge, a pressure sensor and the block's load sampled too.
fn study_case(dir: &Path, end_time: f64) -> PathBuf {
    shipped_case(dir, "tetrapod_dam_break_10mm.toml", |shipped| {
        shipped
            .replace("end_time = 10.0", &format!("end_time = {end_time}"))
            .replace("checkpoint_interval = 0.5", "checkpoint_interval = 0.1")
            .replace("start_time = 1.0", "start_time = 0.02")
            + r#"
[[gauge]]
name = "surge"
position = [0.35, 0.05]
[[pressure_sensor]]
name = "end_wall"
position = [0.5, 0.1, 0.02]
interval = 0.002
average = 0.005
[[load]]
name = "block"
body = "tetrapod"
"#
    })
}

/// Every file a run writes, but the summary (it holds wall-clock times and the rank count).
fn outputs(dir: &Path) -> Vec<(String, Vec<u8>)> {
    let mut out = Vec::new();
    for sub in ["", "snapshots", "instruments"] {
        let Ok(entries) = std::fs::read_dir(dir.join(sub)) else { continue };
        let mut names: Vec<_> = entries.flatten().filter(|e| e.path().is_file()).map(|e| e.path()).collect();
        names.sort();
        for p in names {
            let name = p.strip_prefix(dir).unwrap().display().to_string();
            if name != "summary.json" {
                out.push((name, std::fs::read(&p).unwrap()));
            }
        }
    }
    out
}

fn same_outputs(a: &Path, b: &Path) {
    let (x, y) = (outputs(a), outputs(b));
    let names = |v: &[(String, Vec<u8>)]| v.iter().map(|f| f.0.clone()).collect::<Vec<_>>();
    assert_eq!(names(&x), names(&y));
    assert!(x.len() > 4, "{:?}", names(&x));
    for ((name, p), (_, q)) in x.iter().zip(&y) {
        assert!(p == q, "{name} differs between {} and {}", a.display(), b.display());
    }
}

/// The study's case run on one process; then, if `whole_on_two`, on 2 ranks, which must write the
/// same bytes; then for each (first, then) a run on `first` ranks stopped at its checkpoint at
/// 0.1 s and resumed on `then` ranks, which must end as the uninterrupted run.
fn study_case_on_ranks(end_time: f64, whole_on_two: bool, rank_changes: &[(&str, &str)]) {
    let dir = tempfile::tempdir().unwrap();
    let case = study_case(dir.path(), end_time);
    let one = dir.path().join("one");
    ok(emps(&["run", s(&case), "-o", s(&one), "--quiet"]));
    // The surge has moved the block (so the bodies' columns carry the coupling): 2.4 cm by
    // t = 0.2 s.
    let summary: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(one.join("summary.json")).unwrap()).unwrap();
    let moved = summary["bodies"][0]["displacement"].as_array().unwrap()[0].as_f64().unwrap();
    assert!(moved > 0.01, "the block moved {moved} m");
    let split_summary = |dir: &Path, ranks: u64| {
        let split: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(dir.join("summary.json")).unwrap()).unwrap();
        assert_eq!(split["ranks"], ranks);
        assert!(split["rank0_exchange"]["bytes_sent"].as_u64().unwrap() > 0);
    };
    if whole_on_two {
        let two = dir.path().join("two");
        ok(emps(&["run", s(&case), "-o", s(&two), "--quiet", "--ranks", "2"]));
        same_outputs(&one, &two);
        split_summary(&two, 2);
    }
    for (first, then) in rank_changes {
        let part = dir.path().join(format!("part{first}{then}"));
        ok(emps(&["run", s(&case), "-o", s(&part), "--quiet", "--end-time", "0.1", "--ranks", first]));
        ok(emps(&["run", s(&case), "--resume", s(&part), "--quiet", "--ranks", then]));
        same_outputs(&one, &part);
        if *then != "1" {
            split_summary(&part, then.parse().unwrap());
        }
    }
}

/// The default suite's version: to 0.2 s, a 2-rank run stopped at its checkpoint at 0.1 s and
/// resumed on 3 ranks writes every byte that one process does (log, bodies, instruments,
/// snapshots, checkpoint). (A split checkpoint resumed on one process is checked over mpirun in
/// `.ci/run` and by the solver's rank tests; the long version below checks it here too.)
#[test]
fn the_study_case_on_two_ranks_writes_the_same_bytes_and_checkpoints_change_rank_count() {
    study_case_on_ranks(0.2, false, &[("2", "3")]);
}

/// Opt-in (about 2.5 minutes on 2 cores): to 0.25 s, the whole run on 2 ranks, a 2-rank
/// checkpoint resumed on one process and a one-process checkpoint resumed on 3 ranks.
/// `cargo test --release -p emps-cli --test ranks -- --ignored`
#[test]
#[ignore = "long run (minutes); the default suite runs a shorter version"]
fn the_study_case_moves_its_checkpoints_between_one_two_and_three_ranks() {
    study_case_on_ranks(0.25, true, &[("2", "1"), ("1", "3")]);
}

#[test]
fn more_ranks_than_the_tank_has_cells_along_x_are_refused_before_anything_is_written() {
    let dir = tempfile::tempdir().unwrap();
    let case = concat!(env!("CARGO_MANIFEST_DIR"), "/../../cases/dam_break.toml");
    let out = dir.path().join("out");
    let run = emps(&["run", case, "-o", s(&out), "--ranks", "500"]);
    assert_eq!(run.status.code(), Some(1));
    let err = String::from_utf8_lossy(&run.stderr);
    assert!(err.contains("500 ranks for a tank 123 neighbour cells long") && err.contains("run on at most 123"), "{err}");
    assert_eq!(err.lines().count(), 1, "{err}");
    assert!(!out.exists());
    // `emps check` tells the limit beforehand.
    let check = ok(emps(&["check", case]));
    assert!(String::from_utf8_lossy(&check.stdout).contains("at most 123 ranks, in slabs along x"));
    let zero = emps(&["run", case, "-o", s(&out), "--ranks", "0"]);
    assert_eq!(zero.status.code(), Some(1));
    assert!(!out.exists());
}

/// `mpirun -n 2 emps ARGS`, which must succeed.
#[cfg(feature = "mpi")]
fn mpirun(args: &[&str]) {
    let run = std::process::Command::new("mpirun")
        .args(["--oversubscribe", "-n", "2", env!("CARGO_BIN_EXE_emps")])
        .args(args)
        .env("OMPI_ALLOW_RUN_AS_ROOT", "1")
        .env("OMPI_ALLOW_RUN_AS_ROOT_CONFIRM", "1")
        .output()
        .unwrap();
    assert!(run.status.success(), "{}", String::from_utf8_lossy(&run.stderr));
}

/// Over MPI: `mpirun -n 2` gives the bytes of one process. Built with `--features mpi`; skips
/// where mpirun is not installed.
#[cfg(feature = "mpi")]
#[test]
fn mpirun_with_two_ranks_writes_the_same_bytes_as_one_process() {
    if std::process::Command::new("mpirun").arg("--version").output().is_err() {
        eprintln!("skipped: mpirun not found");
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let case = study_case(dir.path(), 0.15);
    let one = dir.path().join("one");
    ok(emps(&["run", s(&case), "-o", s(&one), "--quiet"]));
    let two = dir.path().join("two");
    mpirun(&["run", s(&case), "-o", s(&two), "--quiet", "--threads", "1"]);
    same_outputs(&one, &two);
    // A 2-rank checkpoint resumed on one process continues bitwise.
    let part = dir.path().join("part");
    mpirun(&["run", s(&case), "-o", s(&part), "--quiet", "--end-time", "0.1"]);
    ok(emps(&["run", s(&case), "--resume", s(&part), "--quiet"]));
    same_outputs(&one, &part);
}

#[test]
fn a_split_resume_from_another_cases_checkpoint_is_refused_on_every_rank() {
    let dir = tempfile::tempdir().unwrap();
    let dam = concat!(env!("CARGO_MANIFEST_DIR"), "/../../cases/dam_break.toml");
    let still = concat!(env!("CARGO_MANIFEST_DIR"), "/../../cases/still_water.toml");
    let out = dir.path().join("out");
    ok(emps(&["run", dam, "-o", s(&out), "--quiet", "--end-time", "0.01"]));
    let before = outputs(&out);
    let run = emps(&["run", still, "--resume", s(&out), "--quiet", "--ranks", "2"]);
    assert_eq!(run.status.code(), Some(1));
    let err = String::from_utf8_lossy(&run.stderr);
    assert!(err.contains("differ from the checkpoint's"), "{err}");
    assert_eq!(err.lines().count(), 1, "{err}");
    // Nothing of the first run was touched.
    assert!(before == outputs(&out));
}

/// Between outputs a split run gathers only the particles around its instruments: every kind
/// reads the same on 3 ranks as on one process (a gauge, a front, a probe, sensors on the floor
/// and on two walls, one averaging, face loads).
#[test]
fn every_instrument_reads_the_same_on_three_ranks() {
    let dir = tempfile::tempdir().unwrap();
    let case = shipped_case(dir.path(), "still_water.toml", |still| {
        still
            + r#"
[[gauge]]
name = "g"
position = [0.05, 0.05]
[[front]]
name = "f"
start = [0.0, 0.05]
[[probe]]
name = "p"
position = [0.1, 0.05, 0.07]
[[pressure_sensor]]
name = "floor"
position = [0.05, 0.05, 0.0]
[[pressure_sensor]]
name = "side"
position = [0.2, 0.05, 0.04]
average = 0.005
[[pressure_sensor]]
name = "side_x0"
position = [0.0, 0.05, 0.1]
interval = 0.002
[[load]]
name = "fl"
face = "floor"
[[load]]
name = "xmin"
face = "x_min"
[[load]]
name = "ymax"
face = "y_max"
"#
    });
    let (one, three) = (dir.path().join("one"), dir.path().join("three"));
    ok(emps(&["run", s(&case), "-o", s(&one), "--quiet", "--end-time", "0.15"]));
    ok(emps(&["run", s(&case), "-o", s(&three), "--quiet", "--end-time", "0.15", "--ranks", "3"]));
    same_outputs(&one, &three);
    assert_eq!(std::fs::read_dir(one.join("instruments")).unwrap().count(), 9);
}

/// In a tank periodic across y the instruments read through the seam, on ranks as on one process:
/// a split run gathers the particles across the seam for them too (a collapsing column, gauges
/// and a probe on the seam, a sensor beside it, floor and end-wall loads).
#[test]
fn instruments_on_a_periodic_seam_read_the_same_on_three_ranks() {
    let dir = tempfile::tempdir().unwrap();
    let case = dir.path().join("periodic.toml");
    std::fs::write(
        &case,
        r#"
[simulation]
spacing = 0.01
end_time = 0.12
wall_slip = "free"
[output]
interval = 0.06
[tank]
min = [0.0, 0.0, 0.0]
max = [0.3, 0.08, 0.2]
periodic = ["y"]
[[fluid]]
min = [0.0, 0.0, 0.0]
max = [0.12, 0.08, 0.14]
[[gauge]]
name = "seam"
position = [0.05, 0.0]
[[gauge]]
name = "top"
position = [0.2, 0.079]
[[probe]]
name = "p"
position = [0.06, 0.001, 0.04]
[[pressure_sensor]]
name = "x0"
position = [0.0, 0.075, 0.03]
[[load]]
name = "floor"
face = "floor"
[[load]]
name = "xmax"
face = "x_max"
"#,
    )
    .unwrap();
    let (one, three) = (dir.path().join("one"), dir.path().join("three"));
    ok(emps(&["run", s(&case), "-o", s(&one), "--quiet"]));
    ok(emps(&["run", s(&case), "-o", s(&three), "--quiet", "--ranks", "3"]));
    same_outputs(&one, &three);
    assert_eq!(std::fs::read_dir(one.join("instruments")).unwrap().count(), 6);
}

/// A blow-up stops every rank at the same step: exit code 3, the same message, and the same last
/// good state as on one process.
#[test]
fn a_split_run_blows_up_as_one_process_does() {
    let dir = tempfile::tempdir().unwrap();
    let case =
        shipped_case(dir.path(), "dam_break.toml", |dam| dam.replace("[simulation]", "[simulation]\ndt = 0.004\ndensity_diffusion = 0"));
    let (one, two) = (dir.path().join("one"), dir.path().join("two"));
    let a = emps(&["run", s(&case), "-o", s(&one), "--quiet", "--end-time", "0.3"]);
    let b = emps(&["run", s(&case), "-o", s(&two), "--quiet", "--end-time", "0.3", "--ranks", "2"]);
    assert_eq!((a.status.code(), b.status.code()), (Some(3), Some(3)));
    let last = |o: &std::process::Output, d: &Path| {
        let e = String::from_utf8_lossy(&o.stderr).lines().last().unwrap_or_default().replace(s(d), "DIR");
        assert!(e.contains("blow-up at t ="), "{e}");
        e
    };
    assert_eq!(last(&a, &one), last(&b, &two));
    same_outputs(&one, &two);
    assert!(two.join("snapshots/last_good.vtu").is_file() && two.join("checkpoint_last_good.bin").is_file());
}

/// `emps bench --ranks 2` reports the split: both ranks own particles, hold a halo and send bytes.
#[test]
fn the_split_benchmark_reports_each_rank() {
    let out = ok(emps(&["bench", "--steps", "5", "--spacing", "0.01", "--ranks", "2", "--json"]));
    let j: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(j["ranks"], 2);
    let ranks = j["per_rank"].as_array().unwrap();
    assert_eq!(ranks.len(), 2);
    let owned: u64 = ranks.iter().map(|r| r["owned"].as_u64().unwrap()).sum();
    assert_eq!(owned, j["particles"].as_u64().unwrap());
    assert!(ranks.iter().all(|r| r["halo"].as_u64().unwrap() > 0 && r["bytes_sent_per_step"].as_f64().unwrap() > 0.0), "{ranks:?}");
    // Each slab has particles to compute while its halo refreshes travel, and an edge that waits.
    assert!(ranks.iter().all(|r| (1..r["owned"].as_u64().unwrap()).contains(&r["interior"].as_u64().unwrap())), "{ranks:?}");
    let refused = emps(&["bench", "--steps", "5", "--spacing", "0.01", "--ranks", "2", "--instruments", "10"]);
    assert_eq!(refused.status.code(), Some(1));
}
