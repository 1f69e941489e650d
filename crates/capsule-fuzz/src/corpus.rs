//! The committed corpus: `tests/data/fuzz/<target>/`, small inputs (valid seeds from
//! [`crate::seeds`], `seed-*`, and inputs the fuzzers found, `crash-*` / `found-*`).

use std::path::PathBuf;

/// `tests/data/fuzz/<target>` of the repository.
pub fn dir(target: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../tests/data/fuzz").join(target)
}

/// Every file of a target's corpus, by name, sorted; an unreadable directory is an error.
pub fn files(target: &str) -> std::io::Result<Vec<(String, Vec<u8>)>> {
    let mut out = Vec::new();
    for entry in std::fs::read_dir(dir(target))? {
        let entry = entry?;
        if entry.file_type()?.is_file() {
            out.push((entry.file_name().to_string_lossy().into_owned(), std::fs::read(entry.path())?));
        }
    }
    out.sort();
    Ok(out)
}
