//! Checkpoints: the complete state of a simulation, so that a resumed run continues bitwise as
//! the uninterrupted one would.
//!
//! Layout: the 8 bytes `EMPSCKP1`, a little-endian u64 header length, a JSON header
//! ([`Header`]), then the particle arrays in order, little-endian: positions and velocities
//! (3 x f64 each), kinds (u8), groups (u16), ids (u32), where the header has a
//! `grid_drift` the neighbour-grid cell of each particle (u32), and where its
//! `density_offset` is true each particle's density-diffusion offset (f64), and where its
//! `packing_average` is true each particle's running average of the packing correction's mean
//! (3 x f32).

use std::io::Write;
use std::path::Path;

use emps_solver::{GridState, Kind, Motion, Parameters, Particles, RigidBody};
use glam::DVec3;
use thiserror::Error;

use crate::{write_atomic, IoError};

const MAGIC: &[u8; 8] = b"EMPSCKP1";

/// Everything but the particle arrays.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Header {
    pub step: u64,
    pub removed: [u64; 4],
    pub particles: usize,
    pub params: Parameters,
    /// The walls with a prescribed motion (gates, paddles).
    pub gates: Vec<Motion>,
    pub bodies: Vec<RigidBody>,
    /// Free-form state of the driver (output counters, rigid bodies' poses...), as JSON.
    pub extra: serde_json::Value,
    /// The neighbour grid's drift bound when its cells follow the particle arrays (older
    /// checkpoints and last-good states have none: the grid is rebuilt on reading).
    #[serde(default)]
    pub grid_drift: Option<f64>,
    /// Whether the particles' density-diffusion offsets follow (a case with
    /// `density_diffusion`, after its first step; older checkpoints have none).
    #[serde(default)]
    pub density_offset: bool,
    /// Whether the particles' running averages of the packing correction's mean follow (a case
    /// with `packing_time`, after its first step; older checkpoints have none).
    #[serde(default)]
    pub packing_average: bool,
}

#[non_exhaustive]
#[derive(Debug, Error)]
pub enum CheckpointError {
    #[error("{path}: {source}")]
    Io { path: String, source: std::io::Error },
    #[error("{path}: not an emps checkpoint (bad magic bytes)")]
    BadMagic { path: String },
    #[error("{path}: damaged checkpoint: {what}")]
    Damaged { path: String, what: String },
    #[error(transparent)]
    Write(#[from] IoError),
}

/// Writes a checkpoint atomically, with the grid state where given (so that a resumed run
/// continues bitwise).
pub fn write_checkpoint(path: &Path, header: &Header, p: &Particles, grid: Option<&GridState>) -> Result<(), CheckpointError> {
    let mut header = header.clone();
    header.grid_drift = grid.map(|g| g.drift);
    header.density_offset = !p.density_offset.is_empty();
    header.packing_average = !p.packing_average.is_empty();
    let json =
        serde_json::to_vec(&header).map_err(|e| CheckpointError::Damaged { path: path.display().to_string(), what: e.to_string() })?;
    write_atomic(path, |w| {
        w.write_all(MAGIC)?;
        w.write_all(&(json.len() as u64).to_le_bytes())?;
        w.write_all(&json)?;
        for v in p.pos.iter().chain(&p.vel) {
            for c in v.to_array() {
                w.write_all(&c.to_le_bytes())?;
            }
        }
        w.write_all(&p.kind.iter().map(|k| *k as u8).collect::<Vec<u8>>())?;
        for g in &p.group {
            w.write_all(&g.to_le_bytes())?;
        }
        for id in &p.id {
            w.write_all(&id.to_le_bytes())?;
        }
        if let Some(g) = grid {
            for c in &g.cells {
                w.write_all(&c.to_le_bytes())?;
            }
        }
        for o in &p.density_offset {
            w.write_all(&o.to_le_bytes())?;
        }
        for c in p.packing_average.iter().flatten() {
            w.write_all(&c.to_le_bytes())?;
        }
        Ok(())
    })?;
    Ok(())
}

/// Reads a checkpoint, checking every length before it allocates.
pub fn read_checkpoint(path: &Path) -> Result<(Header, Particles, Option<GridState>), CheckpointError> {
    let name = path.display().to_string();
    let bytes = std::fs::read(path).map_err(|source| CheckpointError::Io { path: name.clone(), source })?;
    let damaged = |what: &str| CheckpointError::Damaged { path: name.clone(), what: what.to_string() };
    if bytes.len() < 16 || &bytes[..8] != MAGIC {
        return Err(CheckpointError::BadMagic { path: name });
    }
    let hlen = u64::from_le_bytes(bytes[8..16].try_into().unwrap()) as usize;
    if hlen > bytes.len() - 16 {
        return Err(damaged("header longer than the file"));
    }
    let header: Header = serde_json::from_slice(&bytes[16..16 + hlen])
        .map_err(|e| damaged(&format!("its header does not read as this version's (written by another version of emps?): {e}")))?;
    let n = header.particles;
    let body = &bytes[16 + hlen..];
    let per = 24
        + 24
        + 1
        + 2
        + 4
        + if header.grid_drift.is_some() { 4 } else { 0 }
        + if header.density_offset { 8 } else { 0 }
        + if header.packing_average { 12 } else { 0 };
    if (body.len() as u128) != (n as u128) * per {
        return Err(damaged(&format!("{} bytes of particle data for {n} particles", body.len())));
    }
    let f = |o: usize| f64::from_le_bytes(body[o..o + 8].try_into().unwrap());
    let pos = (0..n).map(|i| DVec3::new(f(24 * i), f(24 * i + 8), f(24 * i + 16))).collect();
    let v0 = 24 * n;
    let vel = (0..n).map(|i| DVec3::new(f(v0 + 24 * i), f(v0 + 24 * i + 8), f(v0 + 24 * i + 16))).collect();
    let k0 = 48 * n;
    let kind = body[k0..k0 + n]
        .iter()
        .map(|&k| match k {
            0 => Ok(Kind::Fluid),
            1 => Ok(Kind::Wall),
            2 => Ok(Kind::Dummy),
            3 => Ok(Kind::Rigid),
            _ => Err(damaged(&format!("particle kind {k}"))),
        })
        .collect::<Result<_, _>>()?;
    let g0 = k0 + n;
    let group = (0..n).map(|i| u16::from_le_bytes([body[g0 + 2 * i], body[g0 + 2 * i + 1]])).collect();
    let i0 = g0 + 2 * n;
    let id = (0..n).map(|i| u32::from_le_bytes(body[i0 + 4 * i..i0 + 4 * i + 4].try_into().unwrap())).collect();
    let c0 = i0 + 4 * n;
    let o0 = c0 + if header.grid_drift.is_some() { 4 * n } else { 0 };
    let density_offset = if header.density_offset { (0..n).map(|i| f(o0 + 8 * i)).collect() } else { Vec::new() };
    let a0 = o0 + if header.density_offset { 8 * n } else { 0 };
    let single = |o: usize| f32::from_le_bytes(body[o..o + 4].try_into().unwrap());
    let packing_average =
        if header.packing_average { (0..n).map(|i| [0, 1, 2].map(|c| single(a0 + 12 * i + 4 * c))).collect() } else { Vec::new() };
    let p = Particles { pos, vel, kind, group, id, pressure: vec![0.0; n], number_density: vec![0.0; n], density_offset, packing_average };
    let grid = header.grid_drift.map(|drift| GridState {
        cells: (0..n).map(|i| u32::from_le_bytes(body[c0 + 4 * i..c0 + 4 * i + 4].try_into().unwrap())).collect(),
        drift,
    });
    Ok((header, p, grid))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample() -> (Header, Particles) {
        let mut p = Particles::default();
        for (i, k) in Kind::ALL.iter().enumerate() {
            p.push(DVec3::new(i as f64 * 0.1, 1.0 / 3.0, -2.5e-7), *k, i as u16);
            p.vel[i] = DVec3::new(0.1, -f64::MIN_POSITIVE, 7.0);
        }
        let params = Parameters::new(0.01, 1.0, DVec3::ZERO, DVec3::ONE);
        let header = Header {
            step: 42,
            removed: [1, 2, 3, 4],
            particles: p.len(),
            params,
            gates: vec![],
            bodies: vec![],
            extra: serde_json::json!({ "a": 1 }),
            grid_drift: None,
            density_offset: false,
            packing_average: false,
        };
        (header, p)
    }

    #[test]
    fn a_checkpoint_reads_back_what_was_written_with_or_without_the_grid_offsets_and_averages() {
        let dir = tempfile::tempdir().unwrap();
        let (header, plain) = sample();
        let grid = GridState { cells: vec![3, 3, 9, 12], drift: 1.25e-4 };
        let mut offsets = plain.clone();
        offsets.density_offset = vec![0.25, -1.0 / 3.0, 0.0, f64::MIN_POSITIVE];
        let mut averages = offsets.clone();
        averages.packing_average = vec![[1.5e3, -0.1, f32::MIN_POSITIVE], [0.0; 3], [-7.25, 1.0 / 3.0, 2.0], [f32::MAX, -0.0, 1e-30]];
        let mut averages_alone = plain.clone();
        averages_alone.packing_average = averages.packing_average.clone();
        for (g, p) in [
            (None, &plain),
            (Some(&grid), &plain),
            (None, &offsets),
            (Some(&grid), &offsets),
            (Some(&grid), &averages),
            (None, &averages_alone),
        ] {
            let path = dir.path().join("c.bin");
            write_checkpoint(&path, &header, p, g).unwrap();
            let (h, q, back) = read_checkpoint(&path).unwrap();
            assert_eq!(back.as_ref(), g);
            assert_eq!(q.density_offset, p.density_offset);
            let bits = |p: &Particles| p.packing_average.iter().flatten().map(|c| c.to_bits()).collect::<Vec<_>>();
            assert_eq!(bits(&q), bits(p));
            assert_eq!(h.grid_drift, g.map(|g| g.drift));
            assert_eq!((h.step, h.removed, h.particles, h.extra), (42, [1, 2, 3, 4], 4, header.extra.clone()));
            assert_eq!(
                (q.pos, q.vel, q.kind, q.group, q.id),
                (p.pos.clone(), p.vel.clone(), p.kind.clone(), p.group.clone(), p.id.clone())
            );
            // A file cut short is refused, not misread.
            let bytes = std::fs::read(&path).unwrap();
            std::fs::write(&path, &bytes[..bytes.len() - 4]).unwrap();
            assert!(matches!(read_checkpoint(&path), Err(CheckpointError::Damaged { .. })));
        }
    }

    /// A checkpoint whose header an older emps wrote (here: `cells_per_reach` a single number)
    /// is refused with a message that says so.
    #[test]
    fn a_header_of_another_version_is_named_as_such() {
        let dir = tempfile::tempdir().unwrap();
        let (header, p) = sample();
        let path = dir.path().join("c.bin");
        write_checkpoint(&path, &header, &p, None).unwrap();
        let bytes = std::fs::read(&path).unwrap();
        let hlen = u64::from_le_bytes(bytes[8..16].try_into().unwrap()) as usize;
        let json = String::from_utf8(bytes[16..16 + hlen].to_vec()).unwrap();
        assert!(json.contains("\"cells_per_reach\":[3,1,1]"), "{json}");
        let old = json.replace("\"cells_per_reach\":[3,1,1]", "\"cells_per_reach\":2");
        let mut out = bytes[..8].to_vec();
        out.extend_from_slice(&(old.len() as u64).to_le_bytes());
        out.extend_from_slice(old.as_bytes());
        out.extend_from_slice(&bytes[16 + hlen..]);
        std::fs::write(&path, out).unwrap();
        let e = read_checkpoint(&path).unwrap_err().to_string();
        assert!(e.contains("another version of emps") && e.contains("c.bin"), "{e}");
    }
}
