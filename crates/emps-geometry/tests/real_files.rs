//! The real CAD exports of ../shared/stl against the independently measured figures in
//! ../shared/stl/SOURCES.md (read from that file, not copied here).

mod common;

use common::*;
use emps_geometry::*;

/// Rows of the properties table: (file, triangles, watertight with consistent winding, volume).
fn table(dir: &std::path::Path) -> Vec<(String, usize, bool, f64)> {
    let text = std::fs::read_to_string(dir.join("SOURCES.md")).unwrap();
    text.lines()
        .filter_map(|l| {
            let cols: Vec<&str> = l.split('|').map(str::trim).collect();
            if cols.len() < 11 || !(cols[1].ends_with(".stl") || cols[1].ends_with(".STL")) {
                return None;
            }
            Some((cols[1].to_string(), cols[4].parse().ok()?, cols[8] == "True" && cols[9] == "True", cols[10].parse().ok()?))
        })
        .collect()
}

#[test]
fn every_file_reads_and_watertight_volumes_match_the_reference() {
    let Some(dir) = shared_stl() else { return };
    let rows = table(&dir);
    assert!(rows.len() > 30, "SOURCES.md table not found ({} rows)", rows.len());
    let mut checked = 0;
    for (name, triangles, watertight, volume) in rows {
        let bytes = std::fs::read(dir.join(&name)).unwrap();
        let stl = parse_stl(&bytes).unwrap_or_else(|e| panic!("{name}: {e}"));
        assert_eq!(stl.triangles.len(), triangles, "{name}");
        if !watertight {
            continue;
        }
        let (mesh, report) = repair(&stl.triangles, RepairOptions::default());
        assert!(report.watertight, "{name}: {report:?}");
        let v = mesh_mass_properties(&mesh).volume;
        assert!(
            (v - volume).abs() <= 1e-5 * volume.abs() + 1e-3 * 10f64.powf(volume.abs().log10().floor() - 2.0),
            "{name}: volume {v} vs {volume}"
        );
        checked += 1;
    }
    assert!(checked > 25);
}

/// "Cell-centre counts measured independently" in SOURCES.md, read from its text.
fn stated_counts(dir: &std::path::Path) -> Vec<(String, f64, usize)> {
    let text = std::fs::read_to_string(dir.join("SOURCES.md")).unwrap();
    let mut out = Vec::new();
    let para = text.split("Cell-centre counts").nth(1).unwrap_or("");
    let para = para.split("Counts from").next().unwrap_or("");
    // e.g. "makerlab__tetrapod.stl: 75 at l0 = 10 mm, 581 at 5 mm," and "stlio__bunny_99.stl at l0 = 0.005 (file units): 5 561"
    // Digit groups are separated by spaces ("8 963"): join them first.
    let mut words: Vec<String> = Vec::new();
    for w in para.split_whitespace() {
        let group =
            w.len() >= 3 && w[..3].chars().all(|c| c.is_ascii_digit()) && !w[3..].starts_with(|c: char| c.is_ascii_digit() || c == '.');
        match words.last_mut() {
            Some(prev) if group && (1..=3).contains(&prev.len()) && prev.chars().all(|c| c.is_ascii_digit()) => prev.push_str(w),
            _ => words.push(w.to_string()),
        }
    }
    let mut file = String::new();
    let mut i = 0;
    while i < words.len() {
        let w = words[i].trim_end_matches(':');
        let w = w.to_string();
        if w.ends_with(".stl") {
            file = w.clone();
        }
        if file.contains("tetrapod") && i + 3 < words.len() && words[i + 1] == "at" {
            let count: String = words[i].chars().filter(|c| c.is_ascii_digit()).collect();
            let (value, unit_at) = if words[i + 2] == "l0" { (&words[i + 4], i + 5) } else { (&words[i + 2], i + 3) };
            if let (Ok(c), Ok(mm)) = (count.parse::<usize>(), value.parse::<f64>()) {
                if words.get(unit_at).is_some_and(|u| u.starts_with("mm")) {
                    out.push((file.clone(), mm * 1e-3, c));
                }
            }
        }
        if file.contains("bunny") && words[i] == "units):" {
            let count: String = words[i + 1].chars().filter(|c| c.is_ascii_digit()).collect();
            out.push((file.clone(), 0.005, count.parse().unwrap()));
        }
        i += 1;
    }
    out
}

#[test]
fn cell_centre_counts_match_the_stated_counts() {
    let Some(dir) = shared_stl() else { return };
    let counts = stated_counts(&dir);
    assert!(counts.len() >= 5, "{counts:?}");
    for (file, spacing, expected) in counts {
        let scale = if file.contains("tetrapod") { 1e-3 } else { 1.0 };
        let (mesh, report) = load(&dir.join(&file), scale);
        for method in [InsideMethod::Auto, InsideMethod::Winding] {
            let n = vox(&mesh, report.watertight, spacing, method).indices.len();
            // The reference decides by exact winding number; the fast far field may flip a cell
            // whose winding number is within a hair of 1/2 (bunny: one cell of 5 561).
            let tolerance = if report.watertight { 0 } else { 1 + expected / 1000 };
            assert!(n.abs_diff(expected) <= tolerance, "{file} at {spacing} ({method:?}): {n} vs {expected}");
        }
    }
}

#[test]
fn open_bunny_with_exact_winding_matches_exactly() {
    let Some(dir) = shared_stl() else { return };
    let (mesh, _) = load(&dir.join("stlio__bunny_99.stl"), 1.0);
    let v = voxelize(
        &mesh,
        false,
        &VoxelizeOptions { spacing: 0.005, method: InsideMethod::Winding, beta: f64::INFINITY, ..Default::default() },
    )
    .unwrap();
    assert_eq!(v.indices.len(), 5561);
}

#[test]
fn scanline_and_winding_agree_on_watertight_files() {
    let Some(dir) = shared_stl() else { return };
    for (file, spacing) in [
        ("trimesh__models_torus.STL", 0.05),
        ("trixi__gear.stl", 0.02),
        ("trimesh__models_box.STL", 0.05),
        ("nomstl__MOON_PRISM_POWER.stl", 0.5),
    ] {
        let (mesh, report) = load(&dir.join(file), 1.0);
        assert!(report.watertight);
        let s = vox(&mesh, true, spacing, InsideMethod::Scanline).indices;
        let w = vox(&mesh, true, spacing, InsideMethod::Winding).indices;
        let diff = s.iter().filter(|i| w.binary_search_by(|x| [x[2], x[1], x[0]].cmp(&[i[2], i[1], i[0]])).is_err()).count();
        assert!(diff <= s.len() / 1000, "{file}: {} scanline vs {} winding, {diff} differ", s.len(), w.len());
        let mv = mesh_mass_properties(&mesh).volume;
        let pv = s.len() as f64 * spacing.powi(3);
        assert!((pv - mv).abs() < 0.5 * surface_area(&mesh) * spacing, "{file}: {pv} vs {mv}");
    }
}
