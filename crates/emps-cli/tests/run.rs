//! `emps run` and `emps check` end to end: outputs, determinism across thread counts, resume,
//! blow-up handling and case-file errors.

use std::path::{Path, PathBuf};
mod common;

use common::{emps, ok, s};
use std::process::Output;

/// A small dam break: 6 x 4 x 8 fluid particles at l0 = 1 cm.
fn small_case(dir: &Path, extra: &str) -> PathBuf {
    let text = format!(
        r#"
[simulation]
spacing = 0.01
end_time = 0.06
{extra}

[output]
interval = 0.01
checkpoint_interval = 0.02

[tank]
min = [0.0, 0.0, 0.0]
max = [0.2, 0.04, 0.1]

[[fluid]]
min = [0.0, 0.0, 0.0]
max = [0.06, 0.04, 0.08]
"#
    );
    let p = dir.join("small.toml");
    std::fs::write(&p, text).unwrap();
    p
}

#[test]
fn a_run_writes_snapshots_log_checkpoint_and_summary() {
    let dir = tempfile::tempdir().unwrap();
    let case = small_case(dir.path(), "");
    let out = dir.path().join("out");
    ok(emps(&["run", s(&case), "-o", s(&out), "--quiet"]));
    let summary: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(out.join("summary.json")).unwrap()).unwrap();
    assert_eq!(summary["status"], "finished");
    assert_eq!(summary["particles_initial"]["fluid"], 192);
    for key in [
        "steps",
        "simulated_time",
        "wall_seconds",
        "particle_steps_per_second",
        "fluid_particle_steps_per_second",
        "dt",
        "sound_speed",
        "acoustic_courant",
    ] {
        assert!(summary[key].as_f64().is_some(), "{key}");
    }
    // The fluid rate counts the fluid particles alone (nothing leaves this tank).
    let (rate, fluid_rate) =
        (summary["particle_steps_per_second"].as_f64().unwrap(), summary["fluid_particle_steps_per_second"].as_f64().unwrap());
    let share = 192.0 / summary["particles_initial"]["total"].as_f64().unwrap();
    assert!((fluid_rate / rate - share).abs() < 1e-9 * share, "{fluid_rate} {rate} {share}");
    assert!((summary["simulated_time"].as_f64().unwrap() - 0.06).abs() < summary["dt"].as_f64().unwrap());
    let log = std::fs::read_to_string(out.join("log.csv")).unwrap();
    assert!(log.starts_with("time,step,dt,kinetic_energy,potential_energy,max_speed,max_pressure,fluid_out,particles_out"));
    assert_eq!(log.lines().count(), 1 + 7, "{log}");
    let pvd = std::fs::read_to_string(out.join("particles.pvd")).unwrap();
    assert_eq!(pvd.matches("part=\"0\"").count(), 7);
    assert!(out.join("snapshots/boundary.vtu").exists() && out.join("snapshots/particles_00006.vtu").exists());
    assert!(out.join("checkpoint.bin").exists());
    let reference = &summary["reference"];
    assert!((reference["n0"].as_f64().unwrap() - 5.6695).abs() < 1e-4 && (reference["n0_grad"].as_f64().unwrap() - 23.1676).abs() < 1e-4);
    assert!((reference["lambda0_m2"].as_f64().unwrap() / 1e-4 - 1.4478).abs() < 1e-4);
    // The last snapshot (t = 0.06 s, the checkpoint's state) reads back in a VTU reader with the
    // run's positions and velocities in Float32, its time, and n / n0 (the checkpoint keeps no
    // pressures: for fluid they follow from n / n0 by the equation of state).
    let (h, particles, _) = emps_io::checkpoint::read_checkpoint(&out.join("checkpoint.bin")).unwrap();
    let snap = emps_io::vtu_read::read_vtu(&out.join("snapshots/particles_00006.vtu")).unwrap();
    assert_eq!(snap.time, Some(h.step as f64 * h.params.dt));
    assert!(pvd.contains(&format!("timestep=\"{}\"", snap.time.unwrap())), "{pvd}");
    let ids = &snap.array("id").unwrap().values;
    let pressure = &snap.array("pressure").unwrap().values;
    let ratio = &snap.array("number_density_ratio").unwrap().values;
    let vel = &snap.array("velocity").unwrap().values;
    let c2 = h.params.sound_speed * h.params.sound_speed * h.params.density;
    assert_eq!(snap.array("pressure").unwrap().vtk_type, "Float32");
    let mut checked = 0;
    for i in 0..particles.len() {
        let Some(k) = ids.iter().position(|&v| v == particles.id[i] as f64) else { continue };
        let p = particles.pos[i];
        assert_eq!(snap.points[k], [p.x as f32 as f64, p.y as f32 as f64, p.z as f32 as f64]);
        let u = particles.vel[i];
        assert_eq!(&vel[3 * k..3 * k + 3], &[u.x as f32 as f64, u.y as f32 as f64, u.z as f32 as f64]);
        assert!((pressure[k] - c2 * (ratio[k] - 1.0).max(0.0)).abs() < 1e-6 * c2, "{} against {}", pressure[k], c2 * (ratio[k] - 1.0));
        checked += 1;
    }
    assert_eq!(checked, 192, "every fluid particle is in the snapshot");
    // No temporary file is left anywhere.
    for entry in std::fs::read_dir(&out).unwrap().chain(std::fs::read_dir(out.join("snapshots")).unwrap()) {
        let name = entry.unwrap().file_name().to_string_lossy().to_string();
        assert!(!name.starts_with('.'), "{name}");
    }
}

#[test]
fn results_are_bitwise_the_same_with_one_and_two_threads() {
    let dir = tempfile::tempdir().unwrap();
    let case = small_case(dir.path(), "");
    let (a, b) = (dir.path().join("t1"), dir.path().join("t2"));
    ok(emps(&["run", s(&case), "-o", s(&a), "--threads", "1", "--quiet"]));
    ok(emps(&["run", s(&case), "-o", s(&b), "--threads", "2", "--quiet"]));
    for f in ["checkpoint.bin", "log.csv", "snapshots/particles_00006.vtu"] {
        assert!(std::fs::read(a.join(f)).unwrap() == std::fs::read(b.join(f)).unwrap(), "{f} differs");
    }
}

/// Density diffusion's offsets are part of the state: a run with it is the same on one and two
/// threads, resumed from its checkpoint and on two ranks, and it changes the run.
#[test]
fn a_run_with_density_diffusion_is_the_same_resumed_and_on_one_or_two_threads() {
    same_resumed_on_threads_and_ranks("density_diffusion = 0.1\npacking_correction = 0", "density_diffusion = 0\npacking_correction = 0");
}

/// The packing correction (with density diffusion, as it is meant to run) reads its
/// neighbours' sums across the slabs' seams; with it a run is the same on one and two
/// threads, resumed, and on two and three ranks, and it changes the run.
#[test]
fn a_run_with_the_packing_correction_is_the_same_resumed_and_on_one_or_two_threads() {
    // The step's own mean.
    same_resumed_on_threads_and_ranks("packing_time = 0", "packing_correction = 0");
}

/// The case file's defaults: the packing correction's running averages are kept in the
/// checkpoint and travel between slabs; a run is the same on one and two threads, resumed, on
/// two and three ranks, and it differs from the run that takes out the step's own mean.
#[test]
fn a_run_with_the_packing_corrections_running_average_is_the_same_resumed_and_on_one_or_two_threads() {
    same_resumed_on_threads_and_ranks("", "packing_time = 0");
}

/// Density diffusion's step taken in the gradient's pass (`fused_diffusion`) reads the halo's
/// densities sent with the pressures; a run with it is the same on one and two threads,
/// resumed, and on two and three ranks, and it differs from the defaults' run.
#[test]
fn a_run_with_fused_diffusion_is_the_same_resumed_and_on_one_or_two_threads() {
    same_resumed_on_threads_and_ranks("fused_diffusion = true", "");
}

/// A run of the small case with `extra` in [simulation] is the same on one and two threads,
/// resumed, and on two ranks resumed on three; and it differs from the run with `other`.
fn same_resumed_on_threads_and_ranks(extra: &str, other: &str) {
    let dir = tempfile::tempdir().unwrap();
    let case = small_case(dir.path(), extra);
    let (t1, t2, part) = (dir.path().join("t1"), dir.path().join("t2"), dir.path().join("part"));
    ok(emps(&["run", s(&case), "-o", s(&t1), "--threads", "1", "--quiet"]));
    ok(emps(&["run", s(&case), "-o", s(&t2), "--threads", "2", "--quiet"]));
    ok(emps(&["run", s(&case), "-o", s(&part), "--end-time", "0.03", "--quiet"]));
    let (h, p, _) = emps_io::checkpoint::read_checkpoint(&part.join("checkpoint.bin")).unwrap();
    assert!(h.density_offset && p.density_offset.iter().any(|&o| o != 0.0), "the checkpoint keeps the offsets");
    let averaged = h.params.packing_correction > 0.0 && h.params.packing_time > 0.0;
    assert_eq!(h.packing_average, averaged, "the checkpoint keeps the running averages where the case has them");
    assert!(!averaged || p.packing_average.iter().flatten().any(|&c| c != 0.0), "the averages have grown");
    ok(emps(&["run", s(&case), "--resume", s(&part), "--quiet"]));
    for f in ["checkpoint.bin", "log.csv", "snapshots/particles_00006.vtu"] {
        let a = std::fs::read(t1.join(f)).unwrap();
        assert!(a == std::fs::read(t2.join(f)).unwrap(), "{f} differs between 1 and 2 threads");
        assert!(a == std::fs::read(part.join(f)).unwrap(), "{f} differs resumed");
    }
    let plain = dir.path().join("plain");
    std::fs::create_dir(dir.path().join("p")).unwrap();
    let plain_case = small_case(&dir.path().join("p"), other);
    ok(emps(&["run", s(&plain_case), "-o", s(&plain), "--quiet"]));
    assert!(std::fs::read(plain.join("log.csv")).unwrap() != std::fs::read(t1.join("log.csv")).unwrap());
    // On ranks: the same bytes, and a 2-rank checkpoint (the offsets gathered from the slabs)
    // resumed on 3 ranks continues as the uninterrupted run.
    let two = dir.path().join("two");
    ok(emps(&["run", s(&case), "-o", s(&two), "--ranks", "2", "--quiet"]));
    let split_part = dir.path().join("split_part");
    ok(emps(&["run", s(&case), "-o", s(&split_part), "--end-time", "0.03", "--ranks", "2", "--quiet"]));
    ok(emps(&["run", s(&case), "--resume", s(&split_part), "--ranks", "3", "--quiet"]));
    for f in ["checkpoint.bin", "log.csv", "snapshots/particles_00006.vtu"] {
        let a = std::fs::read(t1.join(f)).unwrap();
        assert!(a == std::fs::read(two.join(f)).unwrap(), "{f} differs on 2 ranks");
        assert!(a == std::fs::read(split_part.join(f)).unwrap(), "{f} differs resumed from 2 ranks on 3");
    }
}

#[test]
fn a_resumed_run_equals_the_uninterrupted_one() {
    let dir = tempfile::tempdir().unwrap();
    let case = small_case(dir.path(), "");
    let (whole, part) = (dir.path().join("whole"), dir.path().join("part"));
    ok(emps(&["run", s(&case), "-o", s(&whole), "--quiet"]));
    ok(emps(&["run", s(&case), "-o", s(&part), "--end-time", "0.03", "--quiet"]));
    ok(emps(&["run", s(&case), "--resume", s(&part), "--quiet"]));
    for f in ["checkpoint.bin", "log.csv", "particles.pvd", "snapshots/particles_00006.vtu"] {
        assert!(std::fs::read(whole.join(f)).unwrap() == std::fs::read(part.join(f)).unwrap(), "{f} differs");
    }
    // Resuming with other physics is refused.
    let other = small_case(dir.path(), "restitution = 0.5");
    let out = emps(&["run", s(&other), "--resume", s(&part), "--quiet"]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("differ"));
}

#[test]
fn a_blow_up_stops_with_a_message_and_keeps_the_last_good_state() {
    let dir = tempfile::tempdir().unwrap();
    // Acoustic Courant number far beyond the stability limit.
    let case = small_case(dir.path(), "dt = 0.004\ndensity_diffusion = 0");
    let out_dir = dir.path().join("out");
    let out = emps(&["run", s(&case), "-o", s(&out_dir), "--quiet"]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(3), "a blow-up has its own exit code: {err}");
    assert!(err.contains("warning") && err.contains("Courant"), "{err}");
    assert!(err.contains("blow-up"), "{err}");
    let summary: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(out_dir.join("summary.json")).unwrap()).unwrap();
    assert_eq!(summary["status"], "blow-up");
    assert!(out_dir.join("snapshots/last_good.vtu").exists());
    assert!(out_dir.join("checkpoint_last_good.bin").exists());
}

#[test]
fn case_errors_name_the_field_and_the_line() {
    let dir = tempfile::tempdir().unwrap();
    let good = std::fs::read_to_string(small_case(dir.path(), "")).unwrap();
    let cases = [
        (good.replace("end_time = 0.06", "end_time = 0.06\nspeling = 3"), "simulation.speling", "unknown field"),
        (good.replace("spacing = 0.01", "spacing = \"fine\""), "simulation.spacing", "invalid type"),
        (good.replace("spacing = 0.01", "spacing = -0.01"), "simulation.spacing", "positive"),
        (good.replace("end_time = 0.06", "end_time = 0.06\nrestitution = 3"), "simulation.restitution", "within 0 to 1"),
        (
            good.replace("end_time = 0.06", "end_time = 0.06\nartificial_viscosity = -0.5"),
            "simulation.artificial_viscosity",
            "within 0 to 1",
        ),
        (good.replace("end_time = 0.06", "end_time = 0.06\npacking_correction = 1.5"), "simulation.packing_correction", "within 0 to 1"),
        (good.replace("end_time = 0.06", "end_time = 0.06\npacking_time = -3"), "simulation.packing_time", "within 0 to infinity seconds"),
        // A dt too long for the default density diffusion names dt and says it is the default.
        (good.replace("end_time = 0.06", "end_time = 0.06\ndt = 0.004"), "simulation.dt", "density_diffusion is 0.1 by default"),
        (good.replace("max = [0.06, 0.04, 0.08]", "max = [0.36, 0.04, 0.08]"), "fluid[0].max", "not inside the tank"),
        (good.replace("max = [0.2, 0.04, 0.1]", "max = [0.2055, 0.04, 0.1]"), "tank.max", "whole number"),
    ];
    for (text, path, what) in cases {
        let f = dir.path().join("bad.toml");
        std::fs::write(&f, &text).unwrap();
        let expected_line = text.lines().position(|l| {
            let key = path.rsplit('.').next().unwrap();
            l.trim_start().starts_with(key.split('[').next().unwrap())
                && (path.starts_with("simulation")
                    || path.starts_with("fluid") && l.contains("0.36")
                    || path.starts_with("tank") && l.contains("0.2055"))
        });
        for cmd in ["check", "run"] {
            let out = emps(&[cmd, s(&f), "-o", s(&dir.path().join("o"))][..if cmd == "check" { 2 } else { 4 }]);
            let err = String::from_utf8_lossy(&out.stderr);
            assert!(!out.status.success(), "{cmd} accepted: {text}");
            assert!(err.contains(path) && err.contains(what), "{cmd}: '{err}' should name {path} and say {what}");
            let line = format!(":{}:", expected_line.unwrap() + 1);
            assert!(err.contains(&line), "{cmd}: '{err}' should name line {line}");
        }
    }
}

#[test]
fn check_prints_counts_and_time_step() {
    let dir = tempfile::tempdir().unwrap();
    let case = small_case(dir.path(), "");
    let out = ok(emps(&["check", s(&case)]));
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(text.contains("192 fluid"), "{text}");
    assert!(text.contains("Courant numbers: acoustic c dt / l0 = 0.400"), "{text}");
    // The defaults beyond the study's method are named, and so is their absence.
    assert!(text.contains("density diffusion: delta 0.1 (") && text.contains("packing correction: on, surface cut-off 0.08"), "{text}");
    let study = small_case(dir.path(), "density_diffusion = 0\npacking_correction = 0");
    let text = String::from_utf8_lossy(&ok(emps(&["check", s(&study)])).stdout).to_string();
    assert!(text.contains("density diffusion: off") && text.contains("packing correction: off"), "{text}");
}

/// Every shipped case is valid as shipped: `emps check` accepts it and builds particles. The
/// armour case settles its layer before it can count (minutes); the armour tests check it with
/// a short settling phase instead (`the_shipped_armour_case_runs_short`).
#[test]
fn every_shipped_case_passes_check() {
    let cases = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../cases");
    let mut names: Vec<PathBuf> =
        std::fs::read_dir(&cases).unwrap().flatten().map(|e| e.path()).filter(|p| p.extension().is_some_and(|e| e == "toml")).collect();
    names.sort();
    let mut checked = 0;
    for case in &names {
        if std::fs::read_to_string(case).unwrap().contains("[[armour]]") {
            eprintln!("{}: armour, checked by the armour tests", case.display());
            continue;
        }
        let out = ok(emps(&["check", s(case)]));
        let text = String::from_utf8_lossy(&out.stdout);
        assert!(text.contains(": valid") && text.contains(" in all)") && !text.contains(" (0 in all)"), "{}: {text}", case.display());
        checked += 1;
    }
    assert!(checked >= 8, "only {checked} shipped cases found in {}", cases.display());
}

fn pvd_has_part(out: &Path, part: u32) -> bool {
    std::fs::read_to_string(out.join("particles.pvd")).unwrap().contains(&format!("part=\"{part}\""))
}

/// A tank with water and a 4 cm box body from an STL file.
fn body_case(dir: &Path, body: &str) -> PathBuf {
    let stl = emps_geometry::to_binary_stl(&emps_geometry::shapes::box_soup(emps_geometry::DVec3::splat(0.04)), "box");
    std::fs::write(dir.join("box.stl"), stl).unwrap();
    let text = format!(
        r#"
[simulation]
spacing = 0.01
end_time = 0.03

[output]
interval = 0.01

[tank]
min = [0.0, 0.0, 0.0]
max = [0.2, 0.1, 0.15]

[[fluid]]
min = [0.0, 0.0, 0.0]
max = [0.2, 0.1, 0.08]

[[body]]
{body}
"#
    );
    let p = dir.join("body.toml");
    std::fs::write(&p, text).unwrap();
    p
}

#[test]
fn a_body_case_writes_bodies_csv_and_a_plot() {
    let dir = tempfile::tempdir().unwrap();
    let case = body_case(dir.path(), "name = \"box\"\nfile = \"box.stl\"\ntranslate = [0.08, 0.03, 0.06]\ndensity = 500.0");
    let out = dir.path().join("out");
    let check = ok(emps(&["check", s(&case)]));
    assert!(String::from_utf8_lossy(&check.stdout).contains("body 'box': 64 particles"), "{}", String::from_utf8_lossy(&check.stdout));
    ok(emps(&["run", s(&case), "-o", s(&out), "--quiet"]));
    let csv = std::fs::read_to_string(out.join("bodies.csv")).unwrap();
    assert!(csv.starts_with("time,body,name,x,y,z,qw,qx,qy,qz,vx,vy,vz,wx,wy,wz,fluid_fx"));
    assert_eq!(csv.lines().count(), 1 + 4);
    let summary: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(out.join("summary.json")).unwrap()).unwrap();
    let b = &summary["bodies"][0];
    assert_eq!(b["particles"], 64);
    // The CAD mass (the STL stores single precision).
    assert!((b["mass"].as_f64().unwrap() / (500.0 * 0.04f64.powi(3)) - 1.0).abs() < 1e-6);
    // Water where the box is was left out: 4 x 4 x 2 cells below the surface at 8 cm.
    assert_eq!(summary["fluid_overlap_removed"], 32);
    // The body's CAD surface at the last output's pose (bodies.csv), in the .pvd as part 2.
    let last: Vec<f64> =
        csv.lines().last().unwrap().split(',').enumerate().filter(|(k, _)| *k != 2).map(|(_, v)| v.parse().unwrap()).collect();
    let (x, q) = (glam::DVec3::new(last[2], last[3], last[4]), glam::DQuat::from_xyzw(last[6], last[7], last[8], last[5]));
    assert!(q.angle_between(glam::DQuat::IDENTITY) > 0.0 || x != glam::DVec3::new(0.08, 0.03, 0.06), "the body should have moved");
    let surface = emps_io::vtu_read::read_vtu(&out.join("snapshots/body0_00003.vtp")).unwrap();
    assert_eq!(surface.time.unwrap(), last[0]);
    let mut corners = 0;
    for v in &surface.points {
        let v = glam::DVec3::from_array(*v);
        // Back in the body frame, every vertex is a corner of the 4 cm box.
        let local = q.inverse() * (v - x);
        assert!((local.abs() - glam::DVec3::splat(0.02)).abs().max_element() < 1e-6, "{local}");
        corners += 1;
    }
    assert_eq!(corners, 8);
    assert!(pvd_has_part(&out, 2));
    let png = dir.path().join("t.png");
    ok(emps(&["plot", s(&out), s(&out), "--labels", "a,b", "-o", s(&png)]));
    assert!(std::fs::read(&png).unwrap().starts_with(b"\x89PNG"));
    // SVG too, with one legend (each label once) over the six panels.
    let svg = dir.path().join("t.svg");
    ok(emps(&["plot", s(&out), "--labels", "run-one", "-o", s(&svg)]));
    let text = std::fs::read_to_string(&svg).unwrap();
    assert!(text.contains("<svg"));
    assert_eq!(text.matches("run-one").count(), 1);
    for title in ["sideways", "fluid force", "contact force"] {
        assert!(text.contains(title), "no {title} panel");
    }
}

#[test]
fn bad_bodies_are_refused_before_any_step() {
    let dir = tempfile::tempdir().unwrap();
    let cases = [
        ("file = \"box.stl\"\ndensity = 0.0", "density"),
        ("file = \"nowhere.stl\"\ndensity = 500.0", "nowhere.stl"),
        ("file = \"box.stl\"\ntranslate = [0.18, 0.03, 0.06]\ndensity = 500.0", "not inside the tank"),
        ("shape = \"sphere\"\ndensity = 500.0", "unknown shape"),
    ];
    for (body, what) in cases {
        let case = body_case(dir.path(), body);
        let out = emps(&["run", s(&case), "-o", s(&dir.path().join("o")), "--quiet"]);
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success(), "{body}");
        assert!(err.contains("body[0]") && err.contains(what), "'{err}' should name the body and say {what}");
        assert!(!dir.path().join("o/summary.json").exists());
    }
}

#[test]
fn an_stl_obstacle_becomes_wall_and_dummy_layers_on_the_lattice() {
    let dir = tempfile::tempdir().unwrap();
    // The body case's 4 cm box, as a fixed obstacle of 4 x 4 x 4 cells with 1 wall and 1 dummy layer.
    let case = body_case(dir.path(), "file = \"box.stl\"\ntranslate = [0.02, 0.03, 0.02]\ndensity = 500.0");
    let text = std::fs::read_to_string(&case)
        .unwrap()
        .replace("[[body]]", "[[obstacle]]")
        .replace("density = 500.0", "wall_layers = 1\ndummy_layers = 1");
    std::fs::write(&case, text).unwrap();
    let out = ok(emps(&["check", s(&case)]));
    let text = String::from_utf8_lossy(&out.stdout).to_string();
    let plain = body_case(dir.path(), "file = \"box.stl\"\ntranslate = [0.1, 0.03, 0.02]\ndensity = 500.0");
    let body_text = std::fs::read_to_string(&plain).unwrap();
    let without = body_text.split("[[body]]").next().unwrap().to_string();
    std::fs::write(&plain, without).unwrap();
    let base = String::from_utf8_lossy(&ok(emps(&["check", s(&plain)])).stdout).to_string();
    let count = |t: &str, what: &str| -> usize {
        let line = t.lines().find(|l| l.contains("particles:")).unwrap();
        let words: Vec<&str> = line.split([' ', ',']).filter(|w| !w.is_empty()).collect();
        words[words.iter().position(|w| *w == what).unwrap() - 1].parse().unwrap()
    };
    // One layer of walls (64 - 8 = 56 cells) and one of dummies (the 8 inner cells); the water
    // there (4 x 4 x 4 cells, all below the surface at 8 cm) is left out.
    assert_eq!(count(&text, "wall") - count(&base, "wall"), 56, "{text}\n{base}");
    assert_eq!(count(&text, "dummy") - count(&base, "dummy"), 8);
    assert_eq!(count(&base, "fluid") - count(&text, "fluid"), 64);
    assert!(text.contains("fluid cells left out where walls, gates or obstacles are: 64"), "{text}");
}

/// The messages a new user met (issue 11), each on one line, naming what is wrong.
#[test]
fn messages_name_what_is_wrong() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let one_line = |out: &Output, code: i32, what: &str| {
        let err = String::from_utf8_lossy(&out.stderr).to_string();
        assert_eq!(out.status.code(), Some(code), "{err}");
        assert_eq!(err.trim_end().lines().count(), 1, "{err}");
        assert!(err.contains(what), "'{err}' should say '{what}'");
        err
    };
    // No case: the missing argument is named.
    one_line(&emps(&["run"]), 2, "<CASE>");
    let case = small_case(d, "");
    // A negative end time is a value, refused as one.
    one_line(&emps(&["run", s(&case), "--end-time", "-1"]), 2, "-1 is not a positive");
    // Resuming from a folder that is not there: said once, and no folder is made.
    let missing = d.join("missing");
    let err = one_line(&emps(&["run", s(&case), "--resume", s(&missing)]), 1, "is not a folder");
    assert!(!err.contains("No such file"), "{err}");
    assert!(!missing.exists());
    // A text file is not taken for a binary STL.
    std::fs::write(d.join("notes.stl"), "These are my notes about the tank, not a mesh.\n".repeat(4)).unwrap();
    one_line(&emps(&["voxelize", s(&d.join("notes.stl")), "--spacing", "0.01"]), 1, "text but not an STL");
    // A non-empty output folder is refused, then replaced with --force; the case is copied.
    let out = d.join("out");
    ok(emps(&["run", s(&case), "-o", s(&out), "--quiet", "--end-time", "0.02"]));
    assert_eq!(std::fs::read_to_string(out.join("case.toml")).unwrap(), std::fs::read_to_string(&case).unwrap());
    let before = std::fs::read(out.join("log.csv")).unwrap();
    one_line(&emps(&["run", s(&case), "-o", s(&out), "--quiet"]), 1, "--force");
    assert_eq!(std::fs::read(out.join("log.csv")).unwrap(), before, "the earlier run's outputs were touched");
    std::fs::write(out.join("notes.txt"), "mine").unwrap();
    ok(emps(&["run", s(&case), "-o", s(&out), "--quiet", "--force", "--end-time", "0.01"]));
    assert!(std::fs::read_to_string(out.join("log.csv")).unwrap().lines().count() < before.iter().filter(|&&b| b == b'\n').count());
    assert_eq!(std::fs::read_to_string(out.join("notes.txt")).unwrap(), "mine");
    one_line(&emps(&["run", s(&case), "--resume", s(&out), "--force"]), 2, "--force");
}

/// A body name with a comma is quoted in bodies.csv, and `emps plot` reads it back.
#[test]
fn a_body_name_with_a_comma_is_quoted() {
    let dir = tempfile::tempdir().unwrap();
    let case = body_case(dir.path(), "name = \"block, \\\"A\\\"\"\nfile = \"box.stl\"\ntranslate = [0.08, 0.03, 0.06]\ndensity = 500.0");
    let out = dir.path().join("out");
    ok(emps(&["run", s(&case), "-o", s(&out), "--quiet"]));
    let csv = std::fs::read_to_string(out.join("bodies.csv")).unwrap();
    let header_columns = csv.lines().next().unwrap().split(',').count();
    let row = csv.lines().nth(1).unwrap();
    assert!(row.contains(",\"block, \"\"A\"\"\","), "{row}");
    // Outside the quotes, the row has the header's columns.
    let mut quoted = false;
    let commas = row.chars().filter(|&c| {
        if c == '"' {
            quoted = !quoted;
        }
        c == ',' && !quoted
    });
    assert_eq!(commas.count() + 1, header_columns);
    let png = dir.path().join("t.png");
    ok(emps(&["plot", s(&out), "-o", s(&png)]));
}

/// An obstacle taller than the tank's walls (a building rising above the open top) is taken:
/// the part above the walls stands in the air.
#[test]
fn an_obstacle_may_rise_above_the_walls() {
    let dir = tempfile::tempdir().unwrap();
    let case = body_case(dir.path(), "file = \"box.stl\"\ntranslate = [0.02, 0.03, 0.02]\ndensity = 500.0");
    let tall = emps_geometry::to_binary_stl(&emps_geometry::shapes::box_soup(emps_geometry::DVec3::new(0.04, 0.04, 0.2)), "tower");
    std::fs::write(dir.path().join("tower.stl"), tall).unwrap();
    // The tank is 0.15 m deep; the tower, standing on the floor, is 0.2 m tall.
    let text = std::fs::read_to_string(&case)
        .unwrap()
        .replace("[[body]]", "[[obstacle]]")
        .replace("\"box.stl\"", "\"tower.stl\"")
        .replace("translate = [0.02, 0.03, 0.02]", "translate = [0.12, 0.05, 0.1]")
        .replace("density = 500.0", "");
    std::fs::write(&case, text).unwrap();
    ok(emps(&["run", s(&case), "-o", s(&dir.path().join("out")), "--quiet"]));
    // Through a side wall it is still refused.
    let text = std::fs::read_to_string(&case).unwrap().replace("translate = [0.12, 0.05, 0.1]", "translate = [0.19, 0.05, 0.1]");
    std::fs::write(&case, text).unwrap();
    let out = emps(&["check", s(&case)]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("outside the tank's walls"));
}

/// `emps render`: a still column seen from the side lands where the camera says; a series and a
/// GIF are written; bad options are refused.
#[test]
fn render_draws_the_water_where_the_camera_says() {
    let dir = tempfile::tempdir().unwrap();
    let case = small_case(dir.path(), "");
    let out = dir.path().join("out");
    ok(emps(&["run", s(&case), "-o", s(&out), "--quiet"]));
    let png = dir.path().join("side.png");
    ok(emps(&["render", s(&out), "--time", "0", "--view", "side", "--width", "400", "--height", "300", "-o", s(&png)]));
    let img = image::open(&png).unwrap().to_rgb8();
    assert_eq!(img.dimensions(), (400, 300));
    // The camera of the side view of the tank [0, 0.2] x [0, 0.04] x [0, 0.1] with its two wall
    // layers (2 cm) below and around.
    let (lo, hi) = (glam::DVec3::new(-0.02, -0.02, -0.02), glam::DVec3::new(0.22, 0.06, 0.1));
    let cam = emps_io::render::Camera::fit_orthographic(lo, hi, glam::DVec3::Y, glam::DVec3::Z, 400, 300);
    let at = |x: f64, z: f64| {
        let q = cam.project(glam::DVec3::new(x, 0.02, z)).unwrap();
        let p = img.get_pixel(q.x as u32, q.y as u32).0;
        p
    };
    let blue = |p: [u8; 3]| p[2] as i32 > p[0] as i32 + 60;
    // Water in the column (x < 0.06, z < 0.08) at t = 0, none beyond it; the back wall behind.
    // (Points at particle centres: the corners between four spheres show the background.)
    for (x, z) in [(0.015, 0.015), (0.035, 0.045), (0.055, 0.065)] {
        assert!(blue(at(x, z)), "no water drawn at ({x}, {z}): {:?}", at(x, z));
    }
    for (x, z) in [(0.105, 0.025), (0.155, 0.055), (0.035, 0.095)] {
        assert!(!blue(at(x, z)), "water drawn at ({x}, {z})");
        assert_ne!(at(x, z), [255, 255, 255], "the back wall is missing at ({x}, {z})");
    }
    // Outside the tank: background.
    let q = cam.project(glam::DVec3::new(0.1, 0.02, 0.125)).unwrap();
    assert_eq!(img.get_pixel(q.x as u32, q.y as u32).0, [255, 255, 255]);
    // A series, a GIF, a pressure picture with its colour bar.
    ok(emps(&["render", s(&out), "--every", "3", "--width", "200", "--height", "150", "-o", s(&dir.path().join("f.png"))]));
    for k in [0, 3, 6] {
        assert!(dir.path().join(format!("f_{k:05}.png")).exists());
    }
    assert!(!dir.path().join("f_00001.png").exists());
    let gif = dir.path().join("a.gif");
    ok(emps(&["render", s(&out), "--gif", s(&gif), "--width", "200", "--height", "150", "--color", "speed"]));
    assert!(std::fs::read(&gif).unwrap().starts_with(b"GIF89a"));
    ok(emps(&["render", s(&out), "--color", "pressure", "--range", "0,2000", "-o", s(&dir.path().join("p.png"))]));
    for (args, what) in [(vec!["--range", "5"], "MIN,MAX"), (vec!["--width", "10"], "64 to 8192"), (vec!["--every", "0"], "at least 1")] {
        let mut all = vec!["render", s(&out), "--color", "speed"];
        all.extend(args);
        let r = emps(&all);
        assert!(!r.status.success() && String::from_utf8_lossy(&r.stderr).contains(what), "{all:?}");
    }
    let r = emps(&["render", s(&dir.path().join("nothing"))]);
    assert!(!r.status.success() && String::from_utf8_lossy(&r.stderr).contains("particles.pvd"));
}

/// `emps surface`: the surface of a still box of water (0.2 x 0.2 x 0.1 m, l0 = 1 cm, on the
/// lattice) has the box's volume within 3 % and its area within 5 % (the reconstruction rounds
/// the box's edges by about l0 / 2); it is the same on a second run; `emps render --surface`
/// draws it.
#[test]
fn the_surface_of_a_still_box_has_its_area_and_volume() {
    let dir = tempfile::tempdir().unwrap();
    let text = r#"
[simulation]
spacing = 0.01
end_time = 0.001
initial_state = "lattice"

[output]
interval = 0.001
checkpoint_interval = 0

[tank]
min = [0.0, 0.0, 0.0]
max = [0.2, 0.2, 0.15]

[[fluid]]
min = [0.0, 0.0, 0.0]
max = [0.2, 0.2, 0.1]
"#;
    let case = dir.path().join("box.toml");
    std::fs::write(&case, text).unwrap();
    let out = dir.path().join("out");
    ok(emps(&["run", s(&case), "-o", s(&out), "--quiet"]));
    ok(emps(&["surface", s(&out)]));
    let file = out.join("snapshots/surface_00000.vtp");
    let first = std::fs::read(&file).unwrap();
    let v = emps_io::vtu_read::read_vtu(&file).unwrap();
    assert_eq!(v.time, Some(0.0));
    let (mut area, mut volume) = (0.0, 0.0);
    for t in &v.triangles {
        let [a, b, c] = t.map(|k| glam::DVec3::from_array(v.points[k as usize]));
        area += 0.5 * (b - a).cross(c - a).length();
        volume += a.dot(b.cross(c)) / 6.0;
    }
    eprintln!("surface of the still box: area {area:.5} m^2 (box 0.16), volume {volume:.6} m^3 (box 0.004)");
    assert!((volume / 0.004 - 1.0).abs() < 0.03, "volume {volume}");
    assert!((area / 0.16 - 1.0).abs() < 0.05, "area {area}");
    assert!(std::fs::read_to_string(out.join("surface.pvd")).unwrap().contains("surface_00000.vtp"));
    ok(emps(&["surface", s(&out)]));
    assert!(std::fs::read(&file).unwrap() == first, "a second reconstruction differs");
    ok(emps(&["render", s(&out), "--surface", "--time", "0", "-o", s(&dir.path().join("s.png")), "--width", "200", "--height", "150"]));
    let r = emps(&["surface", s(&out), "--cube", "3"]);
    assert!(!r.status.success() && String::from_utf8_lossy(&r.stderr).contains("--cube"));
}

/// With a body: a resumed run writes the same bodies.csv, .pvd and body surfaces as the
/// uninterrupted one, and a body at rest shows its last surface file again instead of a new one.
#[test]
fn a_resumed_run_with_a_body_equals_the_uninterrupted_one() {
    let dir = tempfile::tempdir().unwrap();
    let case = body_case(dir.path(), "file = \"box.stl\"\ntranslate = [0.08, 0.03, 0.06]\ndensity = 500.0");
    let whole = dir.path().join("whole");
    ok(emps(&["run", s(&case), "-o", s(&whole), "--quiet"]));
    let part = dir.path().join("part");
    ok(emps(&["run", s(&case), "-o", s(&part), "--quiet", "--end-time", "0.015"]));
    ok(emps(&["run", s(&case), "--resume", s(&part), "--quiet"]));
    for f in ["bodies.csv", "particles.pvd", "log.csv", "snapshots/body0_00003.vtp", "snapshots/particles_00003.vtu"] {
        assert!(std::fs::read(whole.join(f)).unwrap() == std::fs::read(part.join(f)).unwrap(), "{f} differs after the resume");
    }
    // A box in an empty tank settles on the floor within 0.2 s and then shows the same surface
    // file at every later time.
    let dry = dir.path().join("dry.toml");
    let text = "[simulation]\nspacing = 0.01\nend_time = 0.5\nmax_speed = 1.0\n\n[output]\ninterval = 0.05\n\n[tank]\nmin = [0.0, 0.0, 0.0]\nmax = [0.2, 0.1, 0.15]\n\n[[body]]\nfile = \"box.stl\"\ntranslate = [0.08, 0.03, 0.02]\ndensity = 500.0\n";
    std::fs::write(&dry, text).unwrap();
    let out = dir.path().join("dry");
    ok(emps(&["run", s(&dry), "-o", s(&out), "--quiet"]));
    let pvd = std::fs::read_to_string(out.join("particles.pvd")).unwrap();
    let files: Vec<&str> = pvd.lines().filter(|l| l.contains("part=\"2\"")).map(|l| l.split("file=").nth(1).unwrap()).collect();
    assert_eq!(files.len(), 11);
    assert!(files[5..].iter().all(|f| *f == files[4]), "{files:?}");
    assert!(!out.join("snapshots/body0_00008.vtp").exists());
}

/// Resuming with a case whose parameters differ from the checkpoint's is refused, naming each
/// parameter with both values; nothing of the run is touched.
#[test]
fn a_resume_with_other_parameters_names_them() {
    let dir = tempfile::tempdir().unwrap();
    let case = small_case(dir.path(), "");
    let out = dir.path().join("out");
    ok(emps(&["run", s(&case), "-o", s(&out), "--end-time", "0.02", "--quiet"]));
    let before = std::fs::read(out.join("checkpoint.bin")).unwrap();
    let other = dir.path().join("other");
    std::fs::create_dir(&other).unwrap();
    let changed = small_case(&other, "packing_time = 2.0\nrestitution = 0.5");
    let r = emps(&["run", s(&changed), "--resume", s(&out), "--quiet"]);
    assert!(!r.status.success());
    let err = String::from_utf8_lossy(&r.stderr);
    assert!(err.contains("packing_time: 3.0 against 2.0") && err.contains("restitution: 0.2 against 0.5"), "{err}");
    assert!(std::fs::read(out.join("checkpoint.bin")).unwrap() == before);
}
