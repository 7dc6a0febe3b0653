//! Property tests: no byte string makes the STL reader panic, and the reader never reports
//! more triangles than the bytes can hold.

use emps_geometry::*;
use proptest::prelude::*;

fn sample_ascii() -> String {
    to_ascii_stl(&shapes::box_soup(DVec3::new(1.0, 2.0, 3.0)), "box")
}

fn sample_binary() -> Vec<u8> {
    to_binary_stl(&shapes::box_soup(DVec3::new(1.0, 2.0, 3.0)), "box")
}

fn check(bytes: &[u8]) {
    if let Ok(stl) = parse_stl(bytes) {
        assert!(!stl.triangles.is_empty());
        assert!(stl.triangles.iter().flatten().all(|p| p.is_finite()));
        match stl.format {
            StlFormat::Binary => assert!(84 + 50 * stl.triangles.len() <= bytes.len()),
            // An ASCII facet takes at least ~40 bytes.
            StlFormat::Ascii => assert!(40 * stl.triangles.len() <= bytes.len()),
        }
        // Repair and voxelise whatever was read: neither may panic.
        let (mesh, report) = repair(&stl.triangles, RepairOptions::default());
        if !mesh.triangles.is_empty() {
            let spacing = mesh.bounds().diagonal().max(1e-9) / 7.0;
            let _ = voxelize(&mesh, report.watertight, &VoxelizeOptions { spacing, max_cells: 1_000_000, ..Default::default() });
        }
    }
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(2000))]

    #[test]
    fn random_bytes_never_panic(bytes in proptest::collection::vec(any::<u8>(), 0..600)) {
        check(&bytes);
    }

    #[test]
    fn random_text_after_solid_never_panics(tail in "[ -~\n\r\t]{0,400}") {
        check(format!("solid {tail}").as_bytes());
    }

    #[test]
    fn mutated_ascii_never_panics(edits in proptest::collection::vec((any::<usize>(), any::<u8>()), 1..8), cut in any::<usize>()) {
        let mut bytes = sample_ascii().into_bytes();
        for (at, b) in edits {
            let n = bytes.len();
            bytes[at % n] = b;
        }
        let keep = cut % (bytes.len() + 1);
        bytes.truncate(keep.max(bytes.len() / 2));
        check(&bytes);
    }

    #[test]
    fn mutated_binary_never_panics(edits in proptest::collection::vec((any::<usize>(), any::<u8>()), 1..8), cut in any::<usize>()) {
        let mut bytes = sample_binary();
        for (at, b) in edits {
            let n = bytes.len();
            bytes[at % n] = b;
        }
        bytes.truncate(cut % (bytes.len() + 1));
        check(&bytes);
    }
}
