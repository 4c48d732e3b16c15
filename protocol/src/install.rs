//! The layout of a release (`make dist`'s tarball, `make install PREFIX=…`), in one place:
//!
//! ```text
//! bin/             orchestrator, actor, learner (RUNPATH $ORIGIN/../lib)
//! lib/             libmujoco and every other library they load beyond the system's own
//! share/ppo-iox/   third_party/assets (Gymnasium's model files), third_party/dm_control,
//!                  examples/, configs/, docs/, licenses/, README.md
//! ```
//!
//! scripts/dist.sh writes this tree; the binaries find their data through [`share_dir`], so an
//! unpacked release runs from any path, on a host that never saw the build tree.

use std::path::{Path, PathBuf};

/// The release's data folder, relative to its prefix.
pub const SHARE: &str = "share/ppo-iox";
/// Gymnasium's model files within [`SHARE`] (the examples' task files name
/// `../../third_party/dm_control/…`, so the repository's layout is kept).
pub const ASSETS: &str = "third_party/assets";

/// The data folder of the release this executable belongs to (`<exe>/../share/ppo-iox`), when
/// there is one; a binary in a build tree (target/release/) has none.
pub fn share_dir() -> Option<PathBuf> {
    let exe = std::env::current_exe().ok()?;
    share_dir_of(&exe)
}

/// [`share_dir`] of the executable at `exe`.
pub fn share_dir_of(exe: &Path) -> Option<PathBuf> {
    let exe = std::fs::canonicalize(exe).ok()?;
    let dir = exe.parent()?.parent()?.join(SHARE);
    dir.is_dir().then_some(dir)
}

#[cfg(test)]
mod tests {
    #[test]
    fn a_binary_beside_share_finds_it_and_one_in_a_build_tree_finds_none() {
        let root = std::env::temp_dir().join(format!("ppo-install-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&root);
        std::fs::create_dir_all(root.join("bin")).expect("bin");
        std::fs::write(root.join("bin/actor"), b"").expect("exe");
        assert_eq!(super::share_dir_of(&root.join("bin/actor")), None);
        std::fs::create_dir_all(root.join(super::SHARE)).expect("share");
        let found = super::share_dir_of(&root.join("bin/actor")).expect("found");
        assert_eq!(
            found,
            std::fs::canonicalize(root.join(super::SHARE)).expect("c")
        );
        let _ = std::fs::remove_dir_all(&root);
    }
}
