//! Time series appended to CSV files while a run goes on: one header line (names with units),
//! then one row per sample, never rewritten whole. A resumed run cuts each file back to the
//! rows of its checkpoint's time and goes on appending.

use std::fs::{File, OpenOptions};
use std::io::{BufRead, BufReader, BufWriter, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};

use crate::IoError;

/// A CSV file that grows by rows. The first column is the time (s).
pub struct SeriesFile {
    path: PathBuf,
    out: BufWriter<File>,
    columns: usize,
    line: String,
}

impl SeriesFile {
    fn err(path: &Path, source: std::io::Error) -> IoError {
        IoError::Io { path: path.to_path_buf(), source }
    }

    /// Starts a new file (an existing one is replaced) with its header line.
    pub fn create(path: &Path, header: &[String]) -> Result<SeriesFile, IoError> {
        let file = File::create(path).map_err(|e| Self::err(path, e))?;
        let mut s = SeriesFile { path: path.to_path_buf(), out: BufWriter::new(file), columns: header.len(), line: String::new() };
        writeln!(s.out, "{}", header.join(",")).map_err(|e| Self::err(path, e))?;
        Ok(s)
    }

    /// Reopens a file written by a run being resumed: keeps the header and the rows for which
    /// `keep(time)` holds, up to the first that does not (rows are in time order), cuts the rest
    /// (and any unfinished last line), and appends from there. A missing file, or one whose
    /// header differs, is started anew.
    pub fn resume(path: &Path, header: &[String], keep: impl Fn(f64) -> bool) -> Result<SeriesFile, IoError> {
        let Ok(file) = OpenOptions::new().read(true).write(true).open(path) else {
            return Self::create(path, header);
        };
        let mut reader = BufReader::new(&file);
        let mut line = String::new();
        let mut end = reader.read_line(&mut line).map_err(|e| Self::err(path, e))? as u64;
        if line.trim_end_matches(['\r', '\n']) != header.join(",") || !line.ends_with('\n') {
            drop(reader);
            return Self::create(path, header);
        }
        loop {
            line.clear();
            let n = reader.read_line(&mut line).map_err(|e| Self::err(path, e))?;
            if n == 0 || !line.ends_with('\n') {
                break;
            }
            let t = line.split(',').next().and_then(|v| v.trim().parse::<f64>().ok());
            match t {
                Some(t) if keep(t) => end += n as u64,
                _ => break,
            }
        }
        drop(reader);
        file.set_len(end).map_err(|e| Self::err(path, e))?;
        let mut file = file;
        file.seek(SeekFrom::Start(end)).map_err(|e| Self::err(path, e))?;
        Ok(SeriesFile { path: path.to_path_buf(), out: BufWriter::new(file), columns: header.len(), line: String::new() })
    }

    /// Appends a row: the time, then the values (as many as the header has columns after the time).
    pub fn row(&mut self, time: f64, values: &[f64]) -> Result<(), IoError> {
        use std::fmt::Write as _;
        debug_assert_eq!(values.len() + 1, self.columns);
        self.line.clear();
        let _ = write!(self.line, "{time}");
        for v in values {
            let _ = write!(self.line, ",{v}");
        }
        self.line.push('\n');
        self.out.write_all(self.line.as_bytes()).map_err(|e| Self::err(&self.path, e))
    }

    /// Appends rows already formatted as CSV text (each ending with a line break).
    pub fn rows_text(&mut self, text: &str) -> Result<(), IoError> {
        debug_assert!(text.is_empty() || text.ends_with('\n'));
        self.out.write_all(text.as_bytes()).map_err(|e| Self::err(&self.path, e))
    }

    /// Writes what is buffered to the file.
    pub fn flush(&mut self) -> Result<(), IoError> {
        self.out.flush().map_err(|e| Self::err(&self.path, e))
    }

    pub fn path(&self) -> &Path {
        &self.path
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_resumed_series_keeps_the_rows_up_to_the_checkpoint_and_appends() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("s.csv");
        let header = vec!["time [s]".to_string(), "value [m]".to_string()];
        let mut s = SeriesFile::create(&path, &header).unwrap();
        for k in 0..5 {
            s.row(k as f64 * 0.5, &[k as f64]).unwrap();
        }
        s.flush().unwrap();
        drop(s);
        // An unfinished last line, as a killed run may leave.
        std::fs::OpenOptions::new().append(true).open(&path).unwrap().write_all(b"2.5,9").unwrap();
        let mut s = SeriesFile::resume(&path, &header, |t| t <= 1.0 + 1e-9).unwrap();
        s.row(1.5, &[30.0]).unwrap();
        s.flush().unwrap();
        let text = std::fs::read_to_string(&path).unwrap();
        assert_eq!(text, "time [s],value [m]\n0,0\n0.5,1\n1,2\n1.5,30\n");
        // Another header: started anew.
        let other = vec!["time [s]".to_string(), "other [Pa]".to_string()];
        drop(s);
        let s = SeriesFile::resume(&path, &other, |_| true).unwrap();
        drop(s);
        assert_eq!(std::fs::read_to_string(&path).unwrap(), "time [s],other [Pa]\n");
    }
}
