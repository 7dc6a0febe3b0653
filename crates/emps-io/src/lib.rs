//! # emps-io: writing results
//!
//! Point-cloud writers (VTU for ParaView, PLY, CSV) and atomic file writing: every file is written
//! to a temporary name in the same folder and renamed into place once complete, so an interrupted
//! run never leaves a partial file under the final name.

use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

use thiserror::Error;

pub mod render;
pub mod vtu_read;

#[non_exhaustive]
#[derive(Debug, Error)]
pub enum IoError {
    #[error("{path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    #[error("{path}: unknown output extension (expected .vtu, .csv or .ply)")]
    UnknownExtension { path: PathBuf },
    #[error("{path}: field '{name}' has {len} values for {points} points")]
    FieldLength { path: PathBuf, name: String, len: usize, points: usize },
}

/// Writes a file atomically: `write` fills a temporary file beside `path`, which is then synced
/// and renamed to `path`. On error the temporary file is removed and `path` is untouched.
pub fn write_atomic(path: &Path, write: impl FnOnce(&mut BufWriter<File>) -> std::io::Result<()>) -> Result<(), IoError> {
    let err = |source| IoError::Io { path: path.to_path_buf(), source };
    let dir = path.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new("."));
    let name = path.file_name().ok_or_else(|| err(std::io::Error::new(std::io::ErrorKind::InvalidInput, "not a file name")))?;
    let tmp = dir.join(format!(".{}.tmp{}", name.to_string_lossy(), std::process::id()));
    let result = (|| {
        let file = File::create(&tmp)?;
        let mut w = BufWriter::with_capacity(1 << 20, file);
        write(&mut w)?;
        let file = w.into_inner().map_err(|e| e.into_error())?;
        file.sync_all()?;
        std::fs::rename(&tmp, path)
    })();
    if let Err(e) = result {
        let _ = std::fs::remove_file(&tmp);
        return Err(err(e));
    }
    Ok(())
}

/// Data attached to each point.
#[derive(Clone, Copy, Debug)]
pub enum Field<'a> {
    F64(&'a [f64]),
    Vec3(&'a [[f64; 3]]),
    I32(&'a [i32]),
    U8(&'a [u8]),
}

impl Field<'_> {
    fn len(&self) -> usize {
        match self {
            Field::F64(v) => v.len(),
            Field::Vec3(v) => v.len(),
            Field::I32(v) => v.len(),
            Field::U8(v) => v.len(),
        }
    }

    fn vtk_type(&self) -> (&'static str, usize) {
        match self {
            Field::F64(_) => ("Float64", 1),
            Field::Vec3(_) => ("Float64", 3),
            Field::I32(_) => ("Int32", 1),
            Field::U8(_) => ("UInt8", 1),
        }
    }

    fn bytes(&self) -> Vec<u8> {
        match self {
            Field::F64(v) => v.iter().flat_map(|x| x.to_le_bytes()).collect(),
            Field::Vec3(v) => v.iter().flatten().flat_map(|x| x.to_le_bytes()).collect(),
            Field::I32(v) => v.iter().flat_map(|x| x.to_le_bytes()).collect(),
            Field::U8(v) => v.to_vec(),
        }
    }
}

/// A point cloud with named per-point fields.
#[derive(Clone, Copy, Debug)]
pub struct PointCloud<'a> {
    pub points: &'a [[f64; 3]],
    pub fields: &'a [(&'a str, Field<'a>)],
}

impl PointCloud<'_> {
    fn check(&self, path: &Path) -> Result<(), IoError> {
        for (name, f) in self.fields {
            if f.len() != self.points.len() {
                return Err(IoError::FieldLength { path: path.into(), name: name.to_string(), len: f.len(), points: self.points.len() });
            }
        }
        Ok(())
    }
}

/// Writes `cloud` by the extension of `path`: `.vtu`, `.csv` or `.ply`.
pub fn write_points(path: &Path, cloud: &PointCloud) -> Result<(), IoError> {
    match path.extension().and_then(|e| e.to_str()).map(|e| e.to_ascii_lowercase()).as_deref() {
        Some("vtu") => write_vtu(path, cloud),
        Some("csv") => write_csv(path, cloud),
        Some("ply") => write_ply(path, cloud),
        _ => Err(IoError::UnknownExtension { path: path.into() }),
    }
}

/// How a VTU file stores its arrays.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct VtuOptions {
    /// Floating-point arrays (points, vectors, scalars) as Float32 instead of Float64.
    pub float32: bool,
    /// zlib-compressed appended data (`vtkZLibDataCompressor`, blocks of 32 KiB).
    pub compress: bool,
    /// The simulated time, written as the field `TimeValue` that ParaView reads.
    pub time: Option<f64>,
}

impl VtuOptions {
    /// Float64, uncompressed, no time: what `write_vtu` writes.
    pub const RAW: VtuOptions = VtuOptions { float32: false, compress: false, time: None };
    /// The snapshots' default: Float32, compressed, with the time.
    pub fn compact(time: f64) -> VtuOptions {
        VtuOptions { float32: true, compress: true, time: Some(time) }
    }
}

/// Block size of the compressed data (VTK's default).
const BLOCK: usize = 1 << 15;

/// The bytes of one appended array: a UInt64 size header and the data, or VTK's compression
/// header (blocks, block size, size of a partial last block or 0, compressed sizes) and the
/// zlib-compressed blocks (compressed in parallel, each on its own, so the bytes do not depend
/// on the thread count).
fn appended_block(data: Vec<u8>, compress: bool) -> Vec<u8> {
    if !compress {
        let mut out = Vec::with_capacity(8 + data.len());
        out.extend((data.len() as u64).to_le_bytes());
        out.extend(data);
        return out;
    }
    use rayon::prelude::*;
    let blocks: Vec<Vec<u8>> = data
        .par_chunks(BLOCK)
        .map(|chunk| {
            let mut e = flate2::write::ZlibEncoder::new(Vec::with_capacity(chunk.len() / 2), flate2::Compression::fast());
            e.write_all(chunk).and_then(|_| e.finish()).unwrap_or_default()
        })
        .collect();
    let mut out = Vec::new();
    out.extend((blocks.len() as u64).to_le_bytes());
    out.extend((BLOCK as u64).to_le_bytes());
    out.extend(((data.len() % BLOCK) as u64).to_le_bytes());
    for b in &blocks {
        out.extend((b.len() as u64).to_le_bytes());
    }
    for b in blocks {
        out.extend(b);
    }
    out
}

/// A VTK XML file being assembled: the XML of its arrays and their appended blocks.
struct VtkXml {
    xml: String,
    blocks: Vec<Vec<u8>>,
    offset: usize,
    options: VtuOptions,
}

impl VtkXml {
    /// The file header for a data set of `kind` ("UnstructuredGrid", "PolyData"), with the time.
    fn new(kind: &str, options: VtuOptions) -> VtkXml {
        let mut xml = format!(
            "<?xml version=\"1.0\"?>\n<VTKFile type=\"{kind}\" version=\"1.0\" byte_order=\"LittleEndian\" header_type=\"UInt64\"{}>\n  <{kind}>\n",
            if options.compress { " compressor=\"vtkZLibDataCompressor\"" } else { "" }
        );
        if let Some(t) = options.time {
            xml.push_str(&format!(
                "    <FieldData>\n      <DataArray type=\"Float64\" Name=\"TimeValue\" NumberOfTuples=\"1\" format=\"ascii\">{t:?}</DataArray>\n    </FieldData>\n"
            ));
        }
        VtkXml { xml, blocks: Vec::new(), offset: 0, options }
    }

    fn text(&mut self, s: &str) {
        self.xml.push_str(s);
    }

    fn array(&mut self, name: &str, ty: &str, comps: usize, data: Vec<u8>) {
        self.xml.push_str(&format!(
            "        <DataArray type=\"{ty}\" Name=\"{name}\" NumberOfComponents=\"{comps}\" format=\"appended\" offset=\"{}\"/>\n",
            self.offset
        ));
        let block = appended_block(data, self.options.compress);
        self.offset += block.len();
        self.blocks.push(block);
    }

    /// Floating-point values in the file's precision, and that precision's type name.
    fn floats(&self, v: &mut dyn Iterator<Item = f64>) -> (Vec<u8>, &'static str) {
        if self.options.float32 {
            (v.flat_map(|x| (x as f32).to_le_bytes()).collect(), "Float32")
        } else {
            (v.flat_map(|x| x.to_le_bytes()).collect(), "Float64")
        }
    }

    /// Closes the data set `kind` and writes the file atomically.
    fn write(mut self, path: &Path, kind: &str) -> Result<(), IoError> {
        self.xml.push_str(&format!("    </Piece>\n  </{kind}>\n  <AppendedData encoding=\"raw\">\n   _"));
        write_atomic(path, |w| {
            w.write_all(self.xml.as_bytes())?;
            for b in &self.blocks {
                w.write_all(b)?;
            }
            w.write_all(b"\n  </AppendedData>\n</VTKFile>\n")
        })
    }
}

/// VTK XML unstructured grid, binary appended raw data with UInt64 headers, Float64, one vertex
/// cell per point (so ParaView shows the points without a filter).
pub fn write_vtu(path: &Path, cloud: &PointCloud) -> Result<(), IoError> {
    write_vtu_with(path, cloud, VtuOptions::RAW)
}

/// [`write_vtu`] with the storage of `options`.
pub fn write_vtu_with(path: &Path, cloud: &PointCloud, options: VtuOptions) -> Result<(), IoError> {
    cloud.check(path)?;
    let n = cloud.points.len();
    let mut f = VtkXml::new("UnstructuredGrid", options);
    // Compact files hold one poly-vertex cell of all points (no per-point offsets and types);
    // raw ones a vertex cell per point, as they always have.
    let compact = options.float32 || options.compress;
    let cells = if !compact { n } else { usize::from(n > 0) };
    f.text(&format!("    <Piece NumberOfPoints=\"{n}\" NumberOfCells=\"{cells}\">\n      <PointData>\n"));
    for (name, field) in cloud.fields {
        let (ty, comps) = field.vtk_type();
        match field {
            Field::F64(v) => {
                let (data, ty) = f.floats(&mut v.iter().copied());
                f.array(name, ty, comps, data)
            }
            Field::Vec3(v) => {
                let (data, ty) = f.floats(&mut v.iter().flatten().copied());
                f.array(name, ty, comps, data)
            }
            _ => f.array(name, ty, comps, field.bytes()),
        }
    }
    f.text("      </PointData>\n      <Points>\n");
    let (data, ty) = f.floats(&mut cloud.points.iter().flatten().copied());
    f.array("Points", ty, 3, data);
    f.text("      </Points>\n      <Cells>\n");
    if compact && n < i32::MAX as usize {
        f.array("connectivity", "Int32", 1, (0..n as i32).flat_map(|i| i.to_le_bytes()).collect());
        f.array("offsets", "Int32", 1, if n > 0 { (n as i32).to_le_bytes().to_vec() } else { Vec::new() });
        // VTK_POLY_VERTEX
        f.array("types", "UInt8", 1, if n > 0 { vec![2u8] } else { Vec::new() });
    } else if compact {
        f.array("connectivity", "Int64", 1, (0..n as i64).flat_map(|i| i.to_le_bytes()).collect());
        f.array("offsets", "Int64", 1, (n as i64).to_le_bytes().to_vec());
        f.array("types", "UInt8", 1, vec![2u8]);
    } else {
        f.array("connectivity", "Int64", 1, (0..n as i64).flat_map(|i| i.to_le_bytes()).collect());
        f.array("offsets", "Int64", 1, (1..=n as i64).flat_map(|i| i.to_le_bytes()).collect());
        f.array("types", "UInt8", 1, vec![1u8; n]);
    }
    f.text("      </Cells>\n");
    f.write(path, "UnstructuredGrid")
}

/// A triangle surface as VTK XML PolyData (`.vtp`), stored as `options` says.
pub fn write_vtp(path: &Path, vertices: &[[f64; 3]], triangles: &[[u32; 3]], options: VtuOptions) -> Result<(), IoError> {
    let mut f = VtkXml::new("PolyData", options);
    f.text(&format!(
        "    <Piece NumberOfPoints=\"{}\" NumberOfVerts=\"0\" NumberOfLines=\"0\" NumberOfStrips=\"0\" NumberOfPolys=\"{}\">\n      <Points>\n",
        vertices.len(),
        triangles.len()
    ));
    let (data, ty) = f.floats(&mut vertices.iter().flatten().copied());
    f.array("Points", ty, 3, data);
    f.text("      </Points>\n      <Polys>\n");
    // (Int64: a surface is small next to the particles; VTK reads either.)
    f.array("connectivity", "Int64", 1, triangles.iter().flatten().flat_map(|&i| (i as i64).to_le_bytes()).collect());
    f.array("offsets", "Int64", 1, (1..=triangles.len() as i64).flat_map(|k| (3 * k).to_le_bytes()).collect());
    f.text("      </Polys>\n");
    f.write(path, "PolyData")
}

/// CSV with a header line `x,y,z[,fields...]`; vectors as three columns `name_x,name_y,name_z`.
pub fn write_csv(path: &Path, cloud: &PointCloud) -> Result<(), IoError> {
    cloud.check(path)?;
    write_atomic(path, |w| {
        write!(w, "x,y,z")?;
        for (name, f) in cloud.fields {
            match f {
                Field::Vec3(_) => write!(w, ",{name}_x,{name}_y,{name}_z")?,
                _ => write!(w, ",{name}")?,
            }
        }
        writeln!(w)?;
        for (i, p) in cloud.points.iter().enumerate() {
            write!(w, "{},{},{}", p[0], p[1], p[2])?;
            for (_, f) in cloud.fields {
                match f {
                    Field::F64(v) => write!(w, ",{}", v[i])?,
                    Field::Vec3(v) => write!(w, ",{},{},{}", v[i][0], v[i][1], v[i][2])?,
                    Field::I32(v) => write!(w, ",{}", v[i])?,
                    Field::U8(v) => write!(w, ",{}", v[i])?,
                }
            }
            writeln!(w)?;
        }
        Ok(())
    })
}

/// Binary little-endian PLY point cloud (x, y, z as doubles, then the scalar fields).
pub fn write_ply(path: &Path, cloud: &PointCloud) -> Result<(), IoError> {
    cloud.check(path)?;
    write_atomic(path, |w| {
        write!(w, "ply\nformat binary_little_endian 1.0\ncomment written by emps\nelement vertex {}\n", cloud.points.len())?;
        write!(w, "property double x\nproperty double y\nproperty double z\n")?;
        for (name, f) in cloud.fields {
            match f {
                Field::F64(_) => writeln!(w, "property double {name}")?,
                Field::Vec3(_) => write!(w, "property double {name}_x\nproperty double {name}_y\nproperty double {name}_z\n")?,
                Field::I32(_) => writeln!(w, "property int {name}")?,
                Field::U8(_) => writeln!(w, "property uchar {name}")?,
            }
        }
        writeln!(w, "end_header")?;
        for (i, p) in cloud.points.iter().enumerate() {
            for c in p {
                w.write_all(&c.to_le_bytes())?;
            }
            for (_, f) in cloud.fields {
                match f {
                    Field::F64(v) => w.write_all(&v[i].to_le_bytes())?,
                    Field::Vec3(v) => {
                        for c in v[i] {
                            w.write_all(&c.to_le_bytes())?
                        }
                    }
                    Field::I32(v) => w.write_all(&v[i].to_le_bytes())?,
                    Field::U8(v) => w.write_all(&[v[i]])?,
                }
            }
        }
        Ok(())
    })
}

/// Writes bytes atomically.
pub fn write_bytes(path: &Path, bytes: &[u8]) -> Result<(), IoError> {
    write_atomic(path, |w| w.write_all(bytes))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn vtu_layout_is_consistent() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("p.vtu");
        let pts = [[0.0, 1.0, 2.0], [3.0, 4.0, 5.0]];
        let kind = [1i32, 2];
        write_points(&path, &PointCloud { points: &pts, fields: &[("kind", Field::I32(&kind))] }).unwrap();
        let bytes = std::fs::read(&path).unwrap();
        let text = String::from_utf8_lossy(&bytes);
        assert!(text.contains("NumberOfPoints=\"2\""));
        // The appended block starts after '_' and its first array (kind) is 8 + 8 bytes.
        let marker = text.find("encoding=\"raw\">").unwrap();
        let start = marker + bytes[marker..].iter().position(|&b| b == b'_').unwrap() + 1;
        assert_eq!(u64::from_le_bytes(bytes[start..start + 8].try_into().unwrap()), 8);
        assert_eq!(i32::from_le_bytes(bytes[start + 8..start + 12].try_into().unwrap()), 1);
        let points_at = start + 16;
        assert_eq!(u64::from_le_bytes(bytes[points_at..points_at + 8].try_into().unwrap()), 48);
        assert_eq!(f64::from_le_bytes(bytes[points_at + 8 + 24..points_at + 8 + 32].try_into().unwrap()), 3.0);
        // No temporary file is left behind.
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 1);
    }

    #[test]
    fn a_pvd_reads_back_as_written() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("a.pvd");
        let entries = vec![(0.0, "s/p_0.vtu".to_string(), 0), (0.0, "s/b.vtu".to_string(), 1), (0.125, "s/p_1.vtu".to_string(), 0)];
        write_pvd(&path, &entries).unwrap();
        let back = vtu_read::read_pvd(&path).unwrap();
        assert_eq!(back, entries.iter().map(|(t, f, p)| (*t, *p, f.clone())).collect::<Vec<_>>());
        std::fs::write(&path, "<VTKFile><Collection><DataSet timestep=\"x\" file=\"a\"/></Collection></VTKFile>").unwrap();
        assert!(vtu_read::read_pvd(&path).is_err());
    }

    #[test]
    fn compact_vtu_reads_back_with_its_values_and_time() {
        let dir = tempfile::tempdir().unwrap();
        // Enough points for several compressed blocks of 32 KiB.
        let n = 20_000;
        let pts: Vec<[f64; 3]> = (0..n).map(|i| [i as f64 * 0.001, (i % 7) as f64 * 0.1 + 1e-9, 0.5 - i as f64 * 1e-5]).collect();
        let vel: Vec<[f64; 3]> = (0..n).map(|i| [0.1 * (i as f64).sin(), 0.0, -1.0 / 3.0]).collect();
        let p: Vec<f64> = (0..n).map(|i| 1000.0 + i as f64 / 7.0).collect();
        let kind: Vec<u8> = (0..n).map(|i| (i % 4) as u8).collect();
        let id: Vec<i32> = (0..n as i32).rev().collect();
        let fields = [("kind", Field::U8(&kind)), ("velocity", Field::Vec3(&vel)), ("pressure", Field::F64(&p)), ("id", Field::I32(&id))];
        let cloud = PointCloud { points: &pts, fields: &fields };
        let (raw, compact) = (dir.path().join("raw.vtu"), dir.path().join("compact.vtu"));
        write_vtu(&raw, &cloud).unwrap();
        write_vtu_with(&compact, &cloud, VtuOptions::compact(0.125)).unwrap();
        let r = vtu_read::read_vtu(&raw).unwrap();
        let c = vtu_read::read_vtu(&compact).unwrap();
        assert_eq!((r.time, c.time), (None, Some(0.125)));
        assert_eq!(r.points, pts);
        let f32_of = |v: f64| v as f32 as f64;
        assert!(c.points.iter().zip(&pts).all(|(a, b)| (0..3).all(|k| a[k] == f32_of(b[k]))));
        assert_eq!(c.array("pressure").unwrap().vtk_type, "Float32");
        assert!(c.array("pressure").unwrap().values.iter().zip(&p).all(|(a, b)| *a == f32_of(*b)));
        assert_eq!(c.array("velocity").unwrap().values.len(), 3 * n);
        assert_eq!(c.array("velocity").unwrap().values[3 * 5 + 2], f32_of(-1.0 / 3.0));
        assert_eq!(c.array("kind").unwrap().values, r.array("kind").unwrap().values);
        assert_eq!(c.array("id").unwrap().values, id.iter().map(|&v| v as f64).collect::<Vec<_>>());
        let (a, b) = (std::fs::metadata(&raw).unwrap().len(), std::fs::metadata(&compact).unwrap().len());
        assert!(b * 3 < a, "compact {b} bytes against raw {a}");
        // A file cut short is an error, not a panic.
        let bytes = std::fs::read(&compact).unwrap();
        assert!(vtu_read::parse_vtu(&bytes[..bytes.len() / 2]).is_err());
    }

    #[test]
    fn mismatched_field_and_bad_extension_are_errors() {
        let dir = tempfile::tempdir().unwrap();
        let pts = [[0.0; 3]];
        let bad = [1.0, 2.0];
        let cloud = PointCloud { points: &pts, fields: &[("p", Field::F64(&bad))] };
        assert!(matches!(write_points(&dir.path().join("a.csv"), &cloud), Err(IoError::FieldLength { .. })));
        let ok = PointCloud { points: &pts, fields: &[] };
        assert!(matches!(write_points(&dir.path().join("a.txt"), &ok), Err(IoError::UnknownExtension { .. })));
        write_points(&dir.path().join("a.csv"), &ok).unwrap();
        assert_eq!(std::fs::read_to_string(dir.path().join("a.csv")).unwrap(), "x,y,z\n0,0,0\n");
    }
}

/// A ParaView collection (`.pvd`) listing snapshot files with their times and part numbers.
pub fn write_pvd(path: &Path, entries: &[(f64, String, u32)]) -> Result<(), IoError> {
    write_atomic(path, |w| {
        writeln!(w, "<?xml version=\"1.0\"?>\n<VTKFile type=\"Collection\" version=\"0.1\" byte_order=\"LittleEndian\">\n  <Collection>")?;
        for (t, file, part) in entries {
            writeln!(w, "    <DataSet timestep=\"{t}\" group=\"\" part=\"{part}\" file=\"{file}\"/>")?;
        }
        writeln!(w, "  </Collection>\n</VTKFile>")
    })
}

pub mod checkpoint;
pub mod instruments;
pub mod series;
