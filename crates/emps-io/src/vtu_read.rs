//! Reading back the VTU files of a run (snapshots): the subset of VTK XML that ParaView's
//! writers and ours use for point clouds: `UnstructuredGrid` (and the points of `PolyData`, the
//! bodies' surfaces), appended raw data with UInt32 or
//! UInt64 headers, uncompressed or `vtkZLibDataCompressor`, arrays of Float32, Float64, Int8 to
//! Int64 and UInt8 to UInt64 (read as f64), and the `TimeValue` field. Written independently of
//! the writer, from the VTK file-format documentation, so the tests check one against the other.

use std::io::Read;
use std::path::{Path, PathBuf};

use thiserror::Error;

#[non_exhaustive]
#[derive(Debug, Error)]
pub enum VtuReadError {
    #[error("{path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    #[error("{path}: not a VTU file this reader knows: {what}")]
    Format { path: PathBuf, what: String },
}

/// One array of point data (values in file order, `components` per point).
#[derive(Clone, Debug, PartialEq)]
pub struct Array {
    pub name: String,
    pub vtk_type: String,
    pub components: usize,
    pub values: Vec<f64>,
}

/// A point cloud read back.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Vtu {
    pub points: Vec<[f64; 3]>,
    pub point_data: Vec<Array>,
    pub time: Option<f64>,
    /// The triangles of a PolyData surface (its `Polys`, each of three points).
    pub triangles: Vec<[u32; 3]>,
}

impl Vtu {
    /// The point-data array called `name`.
    pub fn array(&self, name: &str) -> Option<&Array> {
        self.point_data.iter().find(|a| a.name == name)
    }
}

/// The value of `key="..."` in a tag's text.
fn attribute<'a>(tag: &'a str, key: &str) -> Option<&'a str> {
    let pat = format!(" {key}=\"");
    let start = tag.find(&pat)? + pat.len();
    let len = tag[start..].find('"')?;
    Some(&tag[start..start + len])
}

fn type_size(ty: &str) -> Option<usize> {
    Some(match ty {
        "Float32" | "Int32" | "UInt32" => 4,
        "Float64" | "Int64" | "UInt64" => 8,
        "Int8" | "UInt8" => 1,
        "Int16" | "UInt16" => 2,
        _ => return None,
    })
}

fn decode(ty: &str, b: &[u8]) -> f64 {
    match ty {
        "Float32" => f32::from_le_bytes(b.try_into().unwrap_or_default()) as f64,
        "Float64" => f64::from_le_bytes(b.try_into().unwrap_or_default()),
        "Int8" => b[0] as i8 as f64,
        "UInt8" => b[0] as f64,
        "Int16" => i16::from_le_bytes(b.try_into().unwrap_or_default()) as f64,
        "UInt16" => u16::from_le_bytes(b.try_into().unwrap_or_default()) as f64,
        "Int32" => i32::from_le_bytes(b.try_into().unwrap_or_default()) as f64,
        "UInt32" => u32::from_le_bytes(b.try_into().unwrap_or_default()) as f64,
        "Int64" => i64::from_le_bytes(b.try_into().unwrap_or_default()) as f64,
        _ => u64::from_le_bytes(b.try_into().unwrap_or_default()) as f64,
    }
}

/// The data sets of a ParaView collection (`.pvd`, as [`crate::write_pvd`] writes it):
/// (time, part, file relative to the collection's folder), in file order.
pub fn read_pvd(path: &Path) -> Result<Vec<(f64, u32, String)>, VtuReadError> {
    let text = std::fs::read_to_string(path).map_err(|source| VtuReadError::Io { path: path.to_path_buf(), source })?;
    let mut out = Vec::new();
    for tag in text.split('<').filter(|t| t.starts_with("DataSet")) {
        let bad = |what: &str| VtuReadError::Format { path: path.to_path_buf(), what: format!("a DataSet {what}") };
        let time = attribute(tag, "timestep").and_then(|t| t.parse::<f64>().ok()).ok_or_else(|| bad("without a numeric timestep"))?;
        let part = attribute(tag, "part").map(|p| p.parse::<u32>()).transpose().map_err(|_| bad("with a part that is not a number"))?;
        let file = attribute(tag, "file").ok_or_else(|| bad("without a file"))?;
        out.push((time, part.unwrap_or(0), file.to_string()));
    }
    Ok(out)
}

/// Reads a VTU file.
pub fn read_vtu(path: &Path) -> Result<Vtu, VtuReadError> {
    let bytes = std::fs::read(path).map_err(|source| VtuReadError::Io { path: path.to_path_buf(), source })?;
    parse_vtu(&bytes).map_err(|what| VtuReadError::Format { path: path.to_path_buf(), what })
}

/// Parses the bytes of a VTU file.
pub fn parse_vtu(bytes: &[u8]) -> Result<Vtu, String> {
    let marker = b"<AppendedData";
    let at = bytes.windows(marker.len()).position(|w| w == marker).ok_or("no <AppendedData> section")?;
    let head = std::str::from_utf8(&bytes[..at]).map_err(|_| "the XML part is not UTF-8")?;
    let underscore = bytes[at..].iter().position(|&b| b == b'_').ok_or("no '_' opening the appended data")?;
    let data = &bytes[at + underscore + 1..];
    let file_tag = head.split("<VTKFile").nth(1).and_then(|t| t.split('>').next()).ok_or("no <VTKFile> tag")?;
    if !matches!(attribute(file_tag, "type"), Some("UnstructuredGrid") | Some("PolyData")) {
        return Err("not an UnstructuredGrid or PolyData".into());
    }
    if attribute(file_tag, "byte_order").unwrap_or("LittleEndian") != "LittleEndian" {
        return Err("big-endian data".into());
    }
    let header = match attribute(file_tag, "header_type").unwrap_or("UInt32") {
        "UInt32" => 4,
        "UInt64" => 8,
        other => return Err(format!("header_type {other}")),
    };
    let compressed = match attribute(file_tag, "compressor") {
        None => false,
        Some("vtkZLibDataCompressor") => true,
        Some(other) => return Err(format!("compressor {other}")),
    };
    let word = |pos: usize| -> Result<usize, String> {
        let b = data.get(pos..pos + header).ok_or("appended data cut short")?;
        Ok(if header == 4 {
            u32::from_le_bytes(b.try_into().unwrap_or_default()) as usize
        } else {
            u64::from_le_bytes(b.try_into().unwrap_or_default()) as usize
        })
    };
    let raw_bytes = |offset: usize| -> Result<Vec<u8>, String> {
        if !compressed {
            let n = word(offset)?;
            return Ok(data.get(offset + header..offset + header + n).ok_or("appended data cut short")?.to_vec());
        }
        let blocks = word(offset)?;
        let block = word(offset + header)?;
        let last = word(offset + 2 * header)?;
        let mut pos = offset + (3 + blocks) * header;
        let mut out = Vec::new();
        for k in 0..blocks {
            let size = word(offset + (3 + k) * header)?;
            let expect = if k + 1 == blocks && last != 0 { last } else { block };
            let chunk = data.get(pos..pos + size).ok_or("compressed block cut short")?;
            let mut d = flate2::read::ZlibDecoder::new(chunk);
            let before = out.len();
            d.read_to_end(&mut out).map_err(|e| format!("zlib: {e}"))?;
            if out.len() - before != expect {
                return Err(format!("block {k} holds {} bytes, the header says {expect}", out.len() - before));
            }
            pos += size;
        }
        Ok(out)
    };
    let mut vtu = Vtu::default();
    let mut section = "";
    let mut polys: (Vec<f64>, Vec<f64>) = (Vec::new(), Vec::new());
    for tag in head.split('<').skip(1) {
        let name = tag.split([' ', '>', '/', '\n']).next().unwrap_or("");
        match name {
            "PointData" | "Points" | "Cells" | "FieldData" | "CellData" | "Polys" => section = name,
            "DataArray" => {
                let ty = attribute(tag, "type").ok_or("DataArray without a type")?.to_string();
                let size = type_size(&ty).ok_or(format!("array type {ty}"))?;
                let array_name = attribute(tag, "Name").unwrap_or("").to_string();
                if section == "FieldData" {
                    if array_name == "TimeValue" {
                        let text = tag.split('>').nth(1).unwrap_or("").trim();
                        vtu.time = text.split_whitespace().next().and_then(|v| v.parse().ok());
                    }
                    continue;
                }
                if section != "PointData" && section != "Points" && section != "Polys" {
                    continue;
                }
                if attribute(tag, "format") != Some("appended") {
                    return Err(format!("array '{array_name}' is not appended"));
                }
                let offset: usize = attribute(tag, "offset").and_then(|v| v.parse().ok()).ok_or("array without an offset")?;
                let components: usize = attribute(tag, "NumberOfComponents").and_then(|v| v.parse().ok()).unwrap_or(1);
                let raw = raw_bytes(offset)?;
                let values: Vec<f64> = raw.chunks_exact(size).map(|b| decode(&ty, b)).collect();
                if section == "Polys" {
                    match array_name.as_str() {
                        "connectivity" => polys.0 = values,
                        "offsets" => polys.1 = values,
                        _ => {}
                    }
                } else if section == "Points" {
                    if components != 3 || !values.len().is_multiple_of(3) {
                        return Err("points are not triples".into());
                    }
                    vtu.points = values.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect();
                } else {
                    vtu.point_data.push(Array { name: array_name, vtk_type: ty, components, values });
                }
            }
            _ => {}
        }
    }
    let mut start = 0usize;
    for &end in &polys.1 {
        let end = end as usize;
        if end != start + 3 || end > polys.0.len() {
            return Err("a polygon that is not a triangle".into());
        }
        let c = &polys.0[start..end];
        if c.iter().any(|&k| k < 0.0 || k as usize >= vtu.points.len()) {
            return Err("a triangle's point is out of range".into());
        }
        vtu.triangles.push([c[0] as u32, c[1] as u32, c[2] as u32]);
        start = end;
    }
    for a in &vtu.point_data {
        if a.values.len() != a.components * vtu.points.len() {
            return Err(format!("array '{}' has {} values for {} points", a.name, a.values.len(), vtu.points.len()));
        }
    }
    Ok(vtu)
}
