//! A dataset made by `capsule dataset`: a directory of session files (MCAP) and its
//! `manifest.json`, which names each session's stomach, camera, trajectory level and split.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::TrainError;

/// Largest manifest accepted, bytes (bounds memory on a wrong file).
const MANIFEST_LIMIT: u64 = 16 << 20;

/// Which part of the dataset a session belongs to (the dataset splits by stomach and camera,
/// never by frame).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize, PartialOrd, Ord)]
#[serde(rename_all = "lowercase")]
pub enum Split {
    Train,
    Validation,
    Test,
}

impl Split {
    pub fn as_str(self) -> &'static str {
        match self {
            Split::Train => "train",
            Split::Validation => "validation",
            Split::Test => "test",
        }
    }
}

impl std::fmt::Display for Split {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

impl std::str::FromStr for Split {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "train" => Ok(Split::Train),
            "validation" => Ok(Split::Validation),
            "test" => Ok(Split::Test),
            other => Err(format!("unknown split `{other}` (train, validation or test)")),
        }
    }
}

/// One session of the manifest.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SessionEntry {
    /// File name inside the dataset directory.
    pub file: String,
    pub split: Split,
    pub stomach: u32,
    pub camera: u32,
    pub trajectory: u32,
    #[serde(default)]
    pub seconds: f64,
    #[serde(default)]
    pub seed: u64,
    #[serde(default)]
    pub frames: u64,
}

#[derive(Debug, Clone, Deserialize)]
struct Manifest {
    #[serde(default)]
    generator: String,
    #[serde(default)]
    split_rule: String,
    sessions: Vec<SessionEntry>,
}

/// An opened dataset: its directory and the sessions its manifest lists.
#[derive(Debug, Clone)]
pub struct Dataset {
    root: PathBuf,
    generator: String,
    split_rule: String,
    sessions: Vec<SessionEntry>,
}

impl Dataset {
    /// Reads `dir/manifest.json` and checks that every session file it names exists inside `dir`.
    pub fn open(dir: &Path) -> Result<Self, TrainError> {
        let path = dir.join("manifest.json");
        let bad = |m: String| TrainError::Dataset(format!("{}: {m}", path.display()));
        let meta = std::fs::metadata(&path).map_err(|e| {
            TrainError::Dataset(format!(
                "{}: {e} (a dataset directory is made by `capsule dataset --out DIR`)",
                path.display()
            ))
        })?;
        if meta.len() > MANIFEST_LIMIT {
            return Err(bad(format!("{} bytes is too large for a manifest", meta.len())));
        }
        let text = std::fs::read_to_string(&path).map_err(|e| bad(e.to_string()))?;
        let manifest: Manifest =
            serde_json::from_str(&text).map_err(|e| bad(format!("not a dataset manifest: {e}")))?;
        if manifest.sessions.is_empty() {
            return Err(bad("lists no sessions".into()));
        }
        for s in &manifest.sessions {
            let name = Path::new(&s.file);
            if name.components().count() != 1 || name.is_absolute() {
                return Err(bad(format!("session file `{}` must be a plain file name inside the dataset", s.file)));
            }
            if !dir.join(name).is_file() {
                return Err(bad(format!("session file `{}` does not exist", s.file)));
            }
        }
        Ok(Self {
            root: dir.to_owned(),
            generator: manifest.generator,
            split_rule: manifest.split_rule,
            sessions: manifest.sessions,
        })
    }

    pub fn root(&self) -> &Path {
        &self.root
    }

    /// Every session of the manifest, in its order.
    pub fn sessions(&self) -> &[SessionEntry] {
        &self.sessions
    }

    /// The sessions of one split.
    pub fn split(&self, split: Split) -> Vec<&SessionEntry> {
        self.sessions.iter().filter(|s| s.split == split).collect()
    }

    /// Path of a session's file.
    pub fn path_of(&self, entry: &SessionEntry) -> PathBuf {
        self.root.join(&entry.file)
    }

    /// The manifest's generator line.
    pub fn generator(&self) -> &str {
        &self.generator
    }

    /// The manifest's description of how sessions were split.
    pub fn split_rule(&self) -> &str {
        &self.split_rule
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;

    #[test]
    fn manifest_is_checked() {
        let dir = std::env::temp_dir().join(format!("capsule-train-ds-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        assert!(matches!(Dataset::open(&dir), Err(TrainError::Dataset(_))));
        std::fs::write(
            dir.join("manifest.json"),
            r#"{"sessions":[{"file":"a.mcap","split":"train","stomach":0,"camera":0,"trajectory":1}]}"#,
        )
        .unwrap();
        let e = Dataset::open(&dir).unwrap_err().to_string();
        assert!(e.contains("a.mcap") && e.contains("does not exist"), "{e}");
        std::fs::write(dir.join("a.mcap"), b"x").unwrap();
        let d = Dataset::open(&dir).unwrap();
        assert_eq!(d.split(Split::Train).len(), 1);
        assert!(d.split(Split::Test).is_empty());
        std::fs::write(
            dir.join("manifest.json"),
            r#"{"sessions":[{"file":"../a.mcap","split":"train","stomach":0,"camera":0,"trajectory":1}]}"#,
        )
        .unwrap();
        assert!(Dataset::open(&dir).unwrap_err().to_string().contains("plain file name"));
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
