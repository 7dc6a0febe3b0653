//! Helpers shared by the end-to-end tests: run the `emps` binary, require success, paths as text.

#![allow(dead_code)]

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

pub fn emps(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_emps")).args(args).output().unwrap()
}

pub fn ok(out: Output) -> Output {
    assert!(out.status.success(), "stderr: {}", String::from_utf8_lossy(&out.stderr));
    out
}

pub fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

/// The shipped case `cases/<name>` changed by `edit`, written into `dir` under the same name.
pub fn shipped_case(dir: &Path, name: &str, edit: impl FnOnce(String) -> String) -> PathBuf {
    let shipped = std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("../../cases").join(name)).unwrap();
    let path = dir.join(name);
    std::fs::write(&path, edit(shipped)).unwrap();
    path
}
