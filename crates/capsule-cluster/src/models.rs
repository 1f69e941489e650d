//! Model bundles for a cluster: the newest fusion and DVO bundles of a registry directory, or
//! random-weights bundles (the documented sizes, untrained) to exercise the plumbing before any
//! model is trained. A random bundle costs exactly what a trained one costs to run.

use std::path::Path;

use capsule_model::{BundleMeta, NetConfig, Normalization, Registry, Variant, Weights};

use crate::ClusterError;

/// The versions of a fusion and a DVO bundle.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Bundles {
    pub fusion: String,
    pub dvo: String,
}

/// The newest valid fusion and DVO bundles in the registry `dir`; `None` if either is missing
/// (or `dir` does not exist). Invalid bundle directories are skipped and reported in the
/// second value.
pub fn find(dir: &Path) -> Result<(Option<Bundles>, Vec<String>), ClusterError> {
    if !dir.is_dir() {
        return Ok((None, Vec::new()));
    }
    let registry =
        Registry::open(dir).map_err(|e| ClusterError::Config(format!("model registry {}: {e}", dir.display())))?;
    let invalid = registry.invalid().iter().map(|b| format!("{}: {}", b.dir.display(), b.error)).collect();
    let fusion = registry.newest(Variant::Fusion).map(|e| e.version().to_string());
    let dvo = registry.newest(Variant::Dvo).map(|e| e.version().to_string());
    Ok((fusion.zip(dvo).map(|(fusion, dvo)| Bundles { fusion, dvo }), invalid))
}

/// Writes random-weights fusion and DVO bundles into `dir` (created if needed; bundles already
/// there with the same version are kept).
pub fn write_random(dir: &Path, seed: u64) -> Result<Bundles, ClusterError> {
    let mut versions = Vec::new();
    for (variant, s) in [(Variant::Fusion, seed), (Variant::Dvo, seed.wrapping_add(1))] {
        let model = |e: capsule_model::ModelError| ClusterError::Config(format!("random {variant} bundle: {e}"));
        let weights = Weights::random(NetConfig::default_for(variant), Normalization::default(), s).map_err(model)?;
        match capsule_model::write_bundle(dir, &weights, BundleMeta::default()) {
            Ok(info) => versions.push(info.version),
            Err(capsule_model::ModelError::BundleExists { version, .. }) => versions.push(version),
            Err(e) => return Err(model(e)),
        }
    }
    Ok(Bundles { fusion: versions[0].clone(), dvo: versions[1].clone() })
}
