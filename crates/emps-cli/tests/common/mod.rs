//! Helpers shared by the end-to-end tests: run the `emps` binary, require success, paths as text.

#![allow(dead_code)]

use std::path::Path;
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
