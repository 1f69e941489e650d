//! A registry directory of bundles (`models/` in the repository).

use std::path::{Path, PathBuf};

use crate::bundle::{Bundle, Manifest};
use crate::runtime::{Model, RuntimeOptions};
use crate::weights::Variant;
use crate::{ModelError, Result};

/// A valid bundle found in the registry.
#[derive(Debug, Clone, PartialEq)]
pub struct RegistryEntry {
    pub dir: PathBuf,
    pub manifest: Manifest,
}

impl RegistryEntry {
    /// The bundle's version.
    pub fn version(&self) -> &str {
        &self.manifest.version
    }
}

/// A directory of the registry that is not a valid bundle, and why.
#[derive(Debug)]
pub struct InvalidBundle {
    pub dir: PathBuf,
    pub error: ModelError,
}

/// The bundles of a registry directory, each verified ([`Bundle::open`]) when the registry
/// was opened. Hidden entries (`.tmp-*` from an interrupted [`crate::write_bundle`]) and plain
/// files are skipped; directories that fail verification are listed in
/// [`Registry::invalid`] and never served.
#[derive(Debug)]
pub struct Registry {
    dir: PathBuf,
    bundles: Vec<RegistryEntry>,
    invalid: Vec<InvalidBundle>,
}

impl Registry {
    /// Scans `dir`. Fails only if `dir` cannot be listed.
    pub fn open(dir: &Path) -> Result<Registry> {
        let read = std::fs::read_dir(dir).map_err(|e| ModelError::io(dir, e))?;
        let mut paths = Vec::new();
        for entry in read {
            let entry = entry.map_err(|e| ModelError::io(dir, e))?;
            let name = entry.file_name();
            if name.to_string_lossy().starts_with('.') {
                continue;
            }
            let path = entry.path();
            if path.is_dir() {
                paths.push(path);
            }
        }
        paths.sort();
        let mut bundles: Vec<RegistryEntry> = Vec::new();
        let mut invalid = Vec::new();
        for path in paths {
            match Bundle::open(&path) {
                Ok(bundle) => {
                    if let Some(other) = bundles.iter().find(|b| b.manifest.version == bundle.manifest.version) {
                        let detail = format!(
                            "duplicate of version {} already served from {}",
                            bundle.manifest.version,
                            other.dir.display()
                        );
                        invalid.push(InvalidBundle { error: ModelError::bundle(&path, detail), dir: path });
                    } else {
                        bundles.push(RegistryEntry { dir: path, manifest: bundle.manifest });
                    }
                }
                Err(error) => invalid.push(InvalidBundle { dir: path, error }),
            }
        }
        // Newest first; ties broken by version so the order is deterministic.
        bundles.sort_by(|a, b| {
            b.manifest.created_unix_ns.cmp(&a.manifest.created_unix_ns).then_with(|| a.version().cmp(b.version()))
        });
        Ok(Registry { dir: dir.to_path_buf(), bundles, invalid })
    }

    /// The registry directory.
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// Every valid bundle, newest first.
    pub fn bundles(&self) -> &[RegistryEntry] {
        &self.bundles
    }

    /// Directories that are not valid bundles, with the reason.
    pub fn invalid(&self) -> &[InvalidBundle] {
        &self.invalid
    }

    /// The newest valid bundle of `variant` (by `created_unix_ns`).
    pub fn newest(&self, variant: Variant) -> Option<&RegistryEntry> {
        self.bundles.iter().find(|b| b.manifest.variant == variant)
    }

    /// The valid bundle of that version.
    pub fn get(&self, version: &str) -> Option<&RegistryEntry> {
        self.bundles.iter().find(|b| b.manifest.version == version)
    }

    /// Loads the bundle of that version (verified again, since the files may have changed).
    pub fn load(&self, version: &str, options: &RuntimeOptions) -> Result<Model> {
        let entry = self.get(version).ok_or_else(|| ModelError::UnknownVersion(version.to_string()))?;
        Model::load_with(&entry.dir, options)
    }
}
