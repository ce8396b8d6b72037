//! The estimator stays pure: no MAVLink, no tokio, no files or sockets, and
//! nothing from the layers above it. Checked on the source text, so a doc link
//! that points up counts too.

use std::path::{Path, PathBuf};

/// Paths the estimator must not name: I/O crates and modules, and every
/// module of the crate that sits above it.
const FORBIDDEN: &[&str] = &[
    "mavlink::",
    "tokio::",
    "std::fs",
    "std::net",
    "crate::core",
    "crate::live",
    "crate::replay",
    "crate::sim",
    "crate::tlog",
    "crate::cli",
    "crate::config",
    "super::core",
    "super::live",
    "super::replay",
    "super::sim",
    "super::tlog",
    "super::cli",
    "super::config",
];

/// The forbidden path a line names, if any. A match must start a path
/// (`xmavlink::` is someone else's) and end a name (`crate::configure` is not
/// `crate::config`).
fn violation(line: &str) -> Option<&'static str> {
    let ident = |c: char| c.is_alphanumeric() || c == '_';
    FORBIDDEN
        .iter()
        .copied()
        .find(|pat| {
            line.match_indices(pat).any(|(at, _)| {
                let before = line[..at].chars().next_back();
                let after = line[at + pat.len()..].chars().next();
                !before.is_some_and(ident) && !(after.is_some_and(ident) && !pat.ends_with("::"))
            })
        }) // `use std::{fs, ...}` names the module without the `std::fs` spelling.
        .or_else(|| {
            let rest = line.split("std::{").nth(1)?;
            let group = rest.split('}').next()?;
            group
                .split(',')
                .map(str::trim)
                .any(|item| item == "fs" || item.starts_with("fs::") || item == "net")
                .then_some("std::{fs | net}")
        })
}

fn rust_files(dir: &Path, out: &mut Vec<PathBuf>) {
    let entries = std::fs::read_dir(dir).unwrap_or_else(|e| panic!("{}: {e}", dir.display()));
    for entry in entries {
        let path = entry.unwrap().path();
        if path.is_dir() {
            rust_files(&path, out);
        } else if path.extension().is_some_and(|e| e == "rs") {
            out.push(path);
        }
    }
}

#[test]
fn the_estimator_imports_no_io_and_nothing_from_above() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("src/estimator");
    let mut files = Vec::new();
    rust_files(&root, &mut files);
    assert!(
        files.len() >= 20,
        "{} files under {}: is this the estimator?",
        files.len(),
        root.display()
    );
    let mut found = Vec::new();
    for file in &files {
        let text = std::fs::read_to_string(file).unwrap();
        for (n, line) in text.lines().enumerate() {
            if let Some(pat) = violation(line) {
                found.push(format!(
                    "{}:{}: {pat}: {}",
                    file.display(),
                    n + 1,
                    line.trim()
                ));
            }
        }
    }
    assert!(
        found.is_empty(),
        "the estimator must stay pure:\n{}",
        found.join("\n")
    );
}

#[test]
fn given_lines_that_reach_out_then_the_check_names_them() {
    assert_eq!(
        violation("use mavlink::dialects::ardupilotmega::MavMessage;"),
        Some("mavlink::")
    );
    assert_eq!(violation("    #[tokio::test]"), Some("tokio::"));
    assert_eq!(violation("use std::fs::File;"), Some("std::fs"));
    assert_eq!(
        violation("use std::{collections::VecDeque, fs};"),
        Some("std::{fs | net}")
    );
    assert_eq!(
        violation("use crate::config::GpsConfig;"),
        Some("crate::config")
    );
    assert_eq!(
        violation("/// see [`crate::core::bridge`]"),
        Some("crate::core")
    );
    assert_eq!(violation("use crate::configure;"), None);
    assert_eq!(violation("use crate::estimator::angle;"), None);
    assert_eq!(violation("//! It knows nothing of MAVLink or tokio."), None);
    assert_eq!(violation("let corefile = my_crate::core_x;"), None);
}
