//! A task's bundle: the task file and every file its MJCF model loads (included XML, meshes,
//! textures, height fields), each with its SHA-256, and the hash of them all: the task's
//! identity. `up` copies a task file's bundle into the run dir (`task/`, with
//! `task/manifest.json`); models and checkpoints record the hash, so a policy is never run on a
//! different task by mistake, and a joining host checks the bundle it is sent.

use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

/// One file of a bundle, its path relative to the bundle's folder (`/`-separated).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct BundleFile {
    pub path: String,
    pub sha256: String,
    pub bytes: u64,
}

/// `task/manifest.json`.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct TaskManifest {
    /// The task's name.
    pub task: String,
    /// A built-in task: `files` are its model's files in the assets folder, not copied.
    pub builtin: bool,
    /// The task file's path in the bundle (a built-in's: its embedded file's name).
    pub task_file: String,
    /// [`bundle_hash`] of `files`.
    pub hash: String,
    /// The task file first, then the model's files in the order MuJoCo reads them.
    pub files: Vec<BundleFile>,
}

/// The SHA-256 of `bytes`, as lower-case hex.
pub fn sha256_hex(bytes: &[u8]) -> String {
    hex(&Sha256::digest(bytes))
}

/// A bundle's identity: the SHA-256 of one `sha256  path` line per file, in order. Moving the
/// whole folder keeps it; changing, adding, removing or renaming any file changes it.
pub fn bundle_hash(files: &[BundleFile]) -> String {
    let mut h = Sha256::new();
    for f in files {
        h.update(format!("{}  {}\n", f.sha256, f.path).as_bytes());
    }
    hex(&h.finalize())
}

/// The short form messages show (the first 12 hex digits).
pub fn short(hash: &str) -> &str {
    &hash[..hash.len().min(12)]
}

fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

impl TaskManifest {
    pub fn to_json(&self) -> String {
        serde_json::to_string_pretty(self).expect("a manifest serializes")
    }

    pub fn from_json(text: &str) -> Result<TaskManifest, String> {
        serde_json::from_str(text).map_err(|e| e.to_string())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sha256_of_known_input() {
        // FIPS 180-2's example.
        assert_eq!(
            sha256_hex(b"abc"),
            "ba7816bf8f01cfea414140de5dae2223b00361a396177a9cb410ff61f20015ad"
        );
    }

    #[test]
    fn the_hash_covers_contents_names_and_order() {
        let f = |path: &str, body: &[u8]| BundleFile {
            path: path.into(),
            sha256: sha256_hex(body),
            bytes: body.len() as u64,
        };
        let base = bundle_hash(&[f("t.toml", b"a"), f("m.xml", b"b")]);
        assert_eq!(base, bundle_hash(&[f("t.toml", b"a"), f("m.xml", b"b")]));
        assert_ne!(base, bundle_hash(&[f("t.toml", b"a"), f("m.xml", b"c")]));
        assert_ne!(base, bundle_hash(&[f("t.toml", b"a"), f("n.xml", b"b")]));
        assert_ne!(base, bundle_hash(&[f("m.xml", b"b"), f("t.toml", b"a")]));
        assert_ne!(base, bundle_hash(&[f("t.toml", b"a")]));
    }
}
