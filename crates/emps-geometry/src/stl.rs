//! STL reading and writing, on bytes (no file access here).
//!
//! Both encodings are read. Detection follows what real exports do, not what the format promises:
//! a file is binary when its size is exactly `84 + 50 n` for the count `n` in its header, even if the
//! 80-byte header starts with `solid` (many CAD tools write that); otherwise a file that starts with
//! `solid` is ASCII, and anything else is binary with a size check. ASCII files may hold several
//! `solid` blocks, CRLF line ends, keywords in any case, and `endsolid` with or without a name.

use glam::DVec3;
use thiserror::Error;

/// A triangle as three corner positions (file units).
pub type Triangle = [DVec3; 3];

/// Which STL encoding a file used.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum StlFormat {
    Ascii,
    Binary,
}

/// The triangles of an STL file, as read (before welding or repair).
#[derive(Clone, Debug, PartialEq)]
pub struct Stl {
    pub format: StlFormat,
    pub triangles: Vec<Triangle>,
    /// Names of the `solid` blocks (ASCII), or the header text up to the first NUL (binary).
    pub solid_names: Vec<String>,
    /// Things that were tolerated but are worth telling the user.
    pub warnings: Vec<String>,
}

/// Why bytes are not a usable STL file. Line numbers are 1-based.
#[non_exhaustive]
#[derive(Debug, Error, PartialEq)]
pub enum StlParseError {
    #[error("the file is empty (0 bytes)")]
    Empty,
    #[error("the file holds no triangles")]
    NoTriangles,
    #[error("binary STL is {actual} bytes, too short for the 84-byte header, and not ASCII STL (it does not start with 'solid')")]
    TooShort { actual: usize },
    #[error("binary STL header promises {promised} triangles ({needed} bytes) but the file has only {actual} bytes")]
    Truncated { promised: u64, needed: u64, actual: usize },
    #[error("binary STL triangle {index}: coordinate is {value} (expected a finite number)")]
    NonFiniteBinary { index: usize, value: f32 },
    #[error("line {line}: expected {expected}, found '{found}'")]
    Syntax { line: usize, expected: &'static str, found: String },
    #[error("line {line}: '{text}' is not a number (expected a vertex coordinate)")]
    BadNumber { line: usize, text: String },
    #[error("line {line}: coordinate '{text}' is not finite (expected a finite number)")]
    NonFiniteAscii { line: usize, text: String },
    #[error("line {line}: facet with {count} vertices (expected at least 3)")]
    TooFewVertices { line: usize, count: usize },
    #[error("end of file inside a facet that starts at line {line} (the file is cut short)")]
    UnexpectedEof { line: usize },
    #[error("line {line}: the text is not valid UTF-8 / ASCII (expected ASCII STL)")]
    NotText { line: usize },
    #[error("the file is text but not an STL: ASCII STL starts with 'solid', this starts with '{start}' (and it is no binary STL either)")]
    TextNotStl { start: String },
}

/// Parses STL bytes of either encoding.
pub fn parse_stl(bytes: &[u8]) -> Result<Stl, StlParseError> {
    if bytes.is_empty() {
        return Err(StlParseError::Empty);
    }
    if bytes.len() >= 84 {
        let n = u32::from_le_bytes([bytes[80], bytes[81], bytes[82], bytes[83]]) as u64;
        if 84 + 50 * n == bytes.len() as u64 {
            return parse_binary(bytes);
        }
    }
    if looks_like_ascii(bytes) {
        return parse_ascii(bytes);
    }
    if is_text(bytes) {
        let line = String::from_utf8_lossy(bytes).lines().map(str::trim).find(|l| !l.is_empty()).unwrap_or("").to_string();
        let start: String = line.chars().take(40).collect();
        return Err(StlParseError::TextNotStl { start: if start.len() < line.len() { format!("{start}...") } else { start } });
    }
    if bytes.len() < 84 {
        return Err(StlParseError::TooShort { actual: bytes.len() });
    }
    parse_binary(bytes)
}

/// Printable ASCII text (tabs, line ends) in the first kilobyte: a binary STL whose size does not
/// match its header has float bytes there.
fn is_text(bytes: &[u8]) -> bool {
    let head = &bytes[..bytes.len().min(1024)];
    head.iter().all(|&b| b == b'\t' || b == b'\n' || b == b'\r' || b == 0x0c || (0x20..0x7f).contains(&b))
}

/// An ASCII STL starts with `solid` (after optional white space) and has no NUL or other control
/// bytes in its first kilobyte.
fn looks_like_ascii(bytes: &[u8]) -> bool {
    let start = bytes.iter().position(|b| !b.is_ascii_whitespace()).unwrap_or(bytes.len());
    let rest = &bytes[start..];
    if rest.len() < 5 || !rest[..5].eq_ignore_ascii_case(b"solid") {
        return false;
    }
    is_text(bytes)
}

fn parse_binary(bytes: &[u8]) -> Result<Stl, StlParseError> {
    let promised = u32::from_le_bytes([bytes[80], bytes[81], bytes[82], bytes[83]]) as u64;
    let needed = 84 + 50 * promised;
    if needed > bytes.len() as u64 {
        return Err(StlParseError::Truncated { promised, needed, actual: bytes.len() });
    }
    let mut warnings = Vec::new();
    if needed < bytes.len() as u64 {
        warnings.push(format!("{} bytes after the {} triangles the header promises were ignored", bytes.len() as u64 - needed, promised));
    }
    let header_end = bytes[..80].iter().position(|&b| b == 0).unwrap_or(80);
    let name = String::from_utf8_lossy(&bytes[..header_end]).trim().to_string();
    // `promised` is bounded by the file size here, so this allocation is what the file holds.
    let mut triangles = Vec::with_capacity(promised as usize);
    for index in 0..promised as usize {
        let rec = &bytes[84 + 50 * index..84 + 50 * index + 50];
        let mut v = [DVec3::ZERO; 3];
        for (c, corner) in v.iter_mut().enumerate() {
            let mut xyz = [0.0f64; 3];
            for (k, value) in xyz.iter_mut().enumerate() {
                let o = 12 + 12 * c + 4 * k;
                let f = f32::from_le_bytes([rec[o], rec[o + 1], rec[o + 2], rec[o + 3]]);
                if !f.is_finite() {
                    return Err(StlParseError::NonFiniteBinary { index, value: f });
                }
                *value = f as f64;
            }
            *corner = DVec3::from_array(xyz);
        }
        triangles.push(v);
    }
    if triangles.is_empty() {
        return Err(StlParseError::NoTriangles);
    }
    Ok(Stl { format: StlFormat::Binary, triangles, solid_names: vec![name], warnings })
}

/// Whitespace-separated words with their line numbers, and the rest of a line on demand
/// (for solid names).
struct Words<'a> {
    text: &'a [u8],
    pos: usize,
    line: usize,
}

impl<'a> Words<'a> {
    fn skip_space(&mut self) {
        while self.pos < self.text.len() && self.text[self.pos].is_ascii_whitespace() {
            if self.text[self.pos] == b'\n' {
                self.line += 1;
            }
            self.pos += 1;
        }
    }

    /// The next word and its line, or None at the end.
    fn next_word(&mut self) -> Option<(&'a [u8], usize)> {
        self.skip_space();
        if self.pos >= self.text.len() {
            return None;
        }
        let start = self.pos;
        while self.pos < self.text.len() && !self.text[self.pos].is_ascii_whitespace() {
            self.pos += 1;
        }
        Some((&self.text[start..self.pos], self.line))
    }

    /// The rest of the current line (trimmed), consumed.
    fn rest_of_line(&mut self) -> &'a [u8] {
        let start = self.pos;
        while self.pos < self.text.len() && self.text[self.pos] != b'\n' {
            self.pos += 1;
        }
        self.text[start..self.pos].trim_ascii()
    }

    /// Peeks whether the rest of the current line has anything but white space.
    fn line_has_more(&self) -> bool {
        let mut p = self.pos;
        while p < self.text.len() && self.text[p] != b'\n' {
            if !self.text[p].is_ascii_whitespace() {
                return true;
            }
            p += 1;
        }
        false
    }
}

fn shown(word: &[u8]) -> String {
    let s = String::from_utf8_lossy(word);
    if s.chars().count() > 40 {
        format!("{}...", s.chars().take(40).collect::<String>())
    } else {
        s.into_owned()
    }
}

fn expect_word(
    words: &mut Words,
    keyword: &'static str,
    expected: &'static str,
    facet_line: Option<usize>,
) -> Result<usize, StlParseError> {
    match words.next_word() {
        Some((w, line)) if w.eq_ignore_ascii_case(keyword.as_bytes()) => Ok(line),
        Some((w, line)) => Err(StlParseError::Syntax { line, expected, found: shown(w) }),
        None => Err(eof(words, facet_line, expected)),
    }
}

fn eof(words: &Words, facet_line: Option<usize>, expected: &'static str) -> StlParseError {
    match facet_line {
        Some(line) => StlParseError::UnexpectedEof { line },
        None => StlParseError::Syntax { line: words.line, expected, found: "end of file".into() },
    }
}

fn parse_number(words: &mut Words, facet_line: usize) -> Result<f64, StlParseError> {
    let (w, line) = words.next_word().ok_or(StlParseError::UnexpectedEof { line: facet_line })?;
    let text = std::str::from_utf8(w).map_err(|_| StlParseError::NotText { line })?;
    let value: f64 = text.parse().map_err(|_| StlParseError::BadNumber { line, text: shown(w) })?;
    if !value.is_finite() {
        return Err(StlParseError::NonFiniteAscii { line, text: shown(w) });
    }
    Ok(value)
}

fn parse_ascii(bytes: &[u8]) -> Result<Stl, StlParseError> {
    let mut words = Words { text: bytes, pos: 0, line: 1 };
    let mut triangles = Vec::new();
    let mut solid_names = Vec::new();
    let mut warnings = Vec::new();
    let mut polygon = Vec::with_capacity(3);
    // Between solids: `solid [name]` or the end.
    while let Some((w, line)) = words.next_word() {
        if !w.eq_ignore_ascii_case(b"solid") {
            return Err(StlParseError::Syntax { line, expected: "'solid'", found: shown(w) });
        }
        let name = words.rest_of_line();
        solid_names.push(String::from_utf8_lossy(name).into_owned());
        // Inside a solid: facets until `endsolid`.
        loop {
            let Some((w, line)) = words.next_word() else {
                warnings.push(format!("solid '{}' has no 'endsolid' before the end of the file", solid_names.last().unwrap()));
                break;
            };
            if w.eq_ignore_ascii_case(b"endsolid") {
                if words.line_has_more() {
                    words.rest_of_line();
                }
                break;
            }
            if !w.eq_ignore_ascii_case(b"facet") {
                return Err(StlParseError::Syntax { line, expected: "'facet' or 'endsolid'", found: shown(w) });
            }
            let facet_line = line;
            // `normal nx ny nz`: the stored normal is not trusted (orientation is rebuilt), but it
            // must be there and be numbers.
            expect_word(&mut words, "normal", "'normal' after 'facet'", Some(facet_line))?;
            for _ in 0..3 {
                let (w, line) = words.next_word().ok_or(StlParseError::UnexpectedEof { line: facet_line })?;
                let ok = std::str::from_utf8(w).ok().and_then(|t| t.parse::<f64>().ok()).is_some();
                if !ok {
                    return Err(StlParseError::BadNumber { line, text: shown(w) });
                }
            }
            expect_word(&mut words, "outer", "'outer loop'", Some(facet_line))?;
            expect_word(&mut words, "loop", "'loop' after 'outer'", Some(facet_line))?;
            polygon.clear();
            loop {
                let (w, line) = words.next_word().ok_or(StlParseError::UnexpectedEof { line: facet_line })?;
                if w.eq_ignore_ascii_case(b"vertex") {
                    let x = parse_number(&mut words, facet_line)?;
                    let y = parse_number(&mut words, facet_line)?;
                    let z = parse_number(&mut words, facet_line)?;
                    polygon.push(DVec3::new(x, y, z));
                } else if w.eq_ignore_ascii_case(b"endloop") {
                    if polygon.len() < 3 {
                        return Err(StlParseError::TooFewVertices { line, count: polygon.len() });
                    }
                    break;
                } else {
                    return Err(StlParseError::Syntax { line, expected: "'vertex' or 'endloop'", found: shown(w) });
                }
            }
            expect_word(&mut words, "endfacet", "'endfacet'", Some(facet_line))?;
            // Polygons with more than three corners are split as a fan.
            for k in 1..polygon.len() - 1 {
                triangles.push([polygon[0], polygon[k], polygon[k + 1]]);
            }
        }
    }
    if triangles.is_empty() {
        return Err(StlParseError::NoTriangles);
    }
    Ok(Stl { format: StlFormat::Ascii, triangles, solid_names, warnings })
}

/// Encodes triangles as binary STL (normals from the corner order).
pub fn to_binary_stl(triangles: &[Triangle], header: &str) -> Vec<u8> {
    let mut out = Vec::with_capacity(84 + 50 * triangles.len());
    let mut head = [0u8; 80];
    // A binary header must not start with "solid", or naive readers take it for ASCII.
    let text = header.trim_start_matches("solid").as_bytes();
    let n = text.len().min(80);
    head[..n].copy_from_slice(&text[..n]);
    out.extend_from_slice(&head);
    out.extend_from_slice(&(triangles.len() as u32).to_le_bytes());
    for t in triangles {
        let n = unit_normal(t);
        for v in [n, t[0], t[1], t[2]] {
            for c in v.to_array() {
                out.extend_from_slice(&(c as f32).to_le_bytes());
            }
        }
        out.extend_from_slice(&0u16.to_le_bytes());
    }
    out
}

/// Encodes triangles as ASCII STL with full f64 precision.
pub fn to_ascii_stl(triangles: &[Triangle], name: &str) -> String {
    use std::fmt::Write;
    let mut s = String::with_capacity(256 * triangles.len() + 64);
    let _ = writeln!(s, "solid {name}");
    for t in triangles {
        let n = unit_normal(t);
        let _ = writeln!(s, "  facet normal {:e} {:e} {:e}\n    outer loop", n.x, n.y, n.z);
        for v in t {
            let _ = writeln!(s, "      vertex {:e} {:e} {:e}", v.x, v.y, v.z);
        }
        let _ = writeln!(s, "    endloop\n  endfacet");
    }
    let _ = writeln!(s, "endsolid {name}");
    s
}

fn unit_normal(t: &Triangle) -> DVec3 {
    (t[1] - t[0]).cross(t[2] - t[0]).normalize_or_zero()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tri() -> Vec<Triangle> {
        vec![[DVec3::ZERO, DVec3::X, DVec3::Y], [DVec3::ZERO, DVec3::Z, DVec3::X]]
    }

    #[test]
    fn binary_round_trip() {
        let b = to_binary_stl(&tri(), "test");
        let s = parse_stl(&b).unwrap();
        assert_eq!(s.format, StlFormat::Binary);
        assert_eq!(s.triangles, tri());
    }

    #[test]
    fn ascii_round_trip_crlf_and_multi_solid() {
        let a = to_ascii_stl(&tri(), "one") + &to_ascii_stl(&tri()[..1], "two");
        let crlf = a.replace('\n', "\r\n");
        for text in [a, crlf] {
            let s = parse_stl(text.as_bytes()).unwrap();
            assert_eq!(s.format, StlFormat::Ascii);
            assert_eq!(s.triangles.len(), 3);
            assert_eq!(s.solid_names, vec!["one", "two"]);
        }
    }

    #[test]
    fn binary_with_solid_header_is_binary() {
        let mut b = to_binary_stl(&tri(), "x");
        b[..5].copy_from_slice(b"solid");
        let s = parse_stl(&b).unwrap();
        assert_eq!(s.format, StlFormat::Binary);
    }

    #[test]
    fn endsolid_without_name_and_missing_endsolid() {
        let a = to_ascii_stl(&tri(), "n").replace("endsolid n", "endsolid");
        assert_eq!(parse_stl(a.as_bytes()).unwrap().triangles.len(), 2);
        let cut = to_ascii_stl(&tri(), "n").replace("endsolid n\n", "");
        let s = parse_stl(cut.as_bytes()).unwrap();
        assert_eq!(s.triangles.len(), 2);
        assert_eq!(s.warnings.len(), 1);
    }

    #[test]
    fn errors_name_the_problem() {
        assert_eq!(parse_stl(b""), Err(StlParseError::Empty));
        let mut b = vec![0u8; 84];
        b[80..84].copy_from_slice(&u32::MAX.to_le_bytes());
        assert!(matches!(parse_stl(&b), Err(StlParseError::Truncated { promised: 4294967295, .. })));
        assert_eq!(parse_stl(&[0u8; 84]), Err(StlParseError::NoTriangles));
        let nan = to_ascii_stl(&tri(), "n").replacen("vertex 0e0", "vertex nan", 1);
        assert!(matches!(parse_stl(nan.as_bytes()), Err(StlParseError::NonFiniteAscii { line: 4, .. })), "{:?}", parse_stl(nan.as_bytes()));
        let bad = "solid x\nfacet normal 0 0 1\nouter loop\nvertex 1 2 banana\n";
        assert_eq!(parse_stl(bad.as_bytes()), Err(StlParseError::BadNumber { line: 4, text: "banana".into() }));
        let cut = "solid x\nfacet normal 0 0 1\nouter loop\nvertex 1 2 3\n";
        assert_eq!(parse_stl(cut.as_bytes()), Err(StlParseError::UnexpectedEof { line: 2 }));
        assert!(matches!(parse_stl(b"hello world"), Err(StlParseError::TextNotStl { .. })));
        assert!(matches!(parse_stl(b"\x00\x01\x02 short binary"), Err(StlParseError::TooShort { .. })));
        let mut bin = to_binary_stl(&tri(), "x");
        bin[84 + 12..84 + 16].copy_from_slice(&f32::INFINITY.to_le_bytes());
        assert!(matches!(parse_stl(&bin), Err(StlParseError::NonFiniteBinary { index: 0, .. })));
    }
}
