//! Where the built-in tasks' model files are.

use std::path::{Path, PathBuf};

/// Environment variable that overrides the asset folder baked in at build time.
pub const ASSETS_ENV: &str = "PPO_ASSETS_DIR";

/// The folder holding Gymnasium's model files: `explicit` (from `--assets`), else `$PPO_ASSETS_DIR`,
/// else the release's beside the executable (`<exe>/../share/ppo-iox/third_party/assets`), else
/// (a binary in its build tree) the `third_party/assets` that scripts/setup.sh filled when it was
/// built.
pub fn assets_dir(explicit: Option<&Path>) -> PathBuf {
    if let Some(dir) = explicit {
        return dir.to_path_buf();
    }
    match std::env::var_os(ASSETS_ENV) {
        Some(dir) if !dir.is_empty() => PathBuf::from(dir),
        _ => match protocol::install::share_dir() {
            Some(share) => share.join(protocol::install::ASSETS),
            None => PathBuf::from(env!("PPO_BUILD_ASSETS_DIR")),
        },
    }
}
