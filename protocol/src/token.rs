//! The run token: 128 random bits that `up` writes into the run dir (owner-only) and every peer
//! presents in its Hello. Children get it in their environment, never on a command line; a
//! process started by hand reads the file.

use std::io::Write;
use std::os::unix::fs::OpenOptionsExt;
use std::path::{Path, PathBuf};

/// The environment variable a spawned child finds the token in.
pub const TOKEN_ENV: &str = "PPO_RUN_TOKEN";

/// A fresh token: 128 bits from the operating system, as 32 hex digits.
pub fn generate() -> std::io::Result<String> {
    let mut bytes = [0u8; 16];
    getrandom::fill(&mut bytes).map_err(|e| std::io::Error::other(e.to_string()))?;
    Ok(bytes.iter().map(|b| format!("{b:02x}")).collect())
}

/// Writes `token` to `dir/token`, readable by its owner alone.
pub fn write(dir: &Path, token: &str) -> std::io::Result<PathBuf> {
    let path = crate::run_dir::RunDir::new(dir).token();
    let mut f = std::fs::OpenOptions::new()
        .write(true)
        .create_new(true)
        .mode(0o600)
        .open(&path)?;
    f.write_all(token.as_bytes())?;
    f.sync_all()?;
    Ok(path)
}

/// A token's text is 32 hex digits.
pub fn valid(token: &str) -> bool {
    token.len() == 32 && token.bytes().all(|b| b.is_ascii_hexdigit())
}

/// The token a peer presents: `--token-file F`, else `$PPO_RUN_TOKEN`, else `runs/<run>/token`
/// (where `up` puts it by default). The error says where it looked and what to pass.
pub fn find(file: Option<&Path>, run: &str) -> Result<String, String> {
    let from_file = |path: &Path| -> Result<String, String> {
        let text = std::fs::read_to_string(path)
            .map_err(|e| format!("cannot read the run token {}: {e}", path.display()))?;
        let token = text.trim().to_string();
        if valid(&token) {
            Ok(token)
        } else {
            Err(format!("{} does not hold a run token", path.display()))
        }
    };
    if let Some(path) = file {
        return from_file(path);
    }
    if let Ok(token) = std::env::var(TOKEN_ENV) {
        return if valid(&token) {
            Ok(token)
        } else {
            Err(format!("${TOKEN_ENV} does not hold a run token"))
        };
    }
    let default = crate::run_dir::RunDir::new(Path::new("runs").join(run)).token();
    if default.is_file() {
        return from_file(&default);
    }
    Err(format!(
        "no run token: pass --token-file <run dir>/{} (`up` printed the run dir)",
        crate::run_dir::TOKEN
    ))
}

/// Compares two tokens in time independent of where they differ.
pub fn matches(a: &str, b: &str) -> bool {
    a.len() == b.len()
        && a.bytes()
            .zip(b.bytes())
            .fold(0u8, |acc, (x, y)| acc | (x ^ y))
            == 0
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tokens_are_fresh_hex_and_their_file_is_owner_only() {
        let (a, b) = (generate().expect("os rng"), generate().expect("os rng"));
        assert!(valid(&a) && valid(&b) && a != b);
        let dir = std::env::temp_dir().join(format!("ppo-token-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).expect("dir");
        let path = write(&dir, &a).expect("write");
        use std::os::unix::fs::PermissionsExt;
        let mode = std::fs::metadata(&path).expect("meta").permissions().mode() & 0o777;
        assert_eq!(mode, 0o600);
        assert_eq!(find(Some(&path), "x"), Ok(a.clone()));
        assert!(
            write(&dir, &b).is_err(),
            "an existing token is never overwritten"
        );
        std::fs::write(dir.join("bad"), "not a token").expect("write");
        assert!(find(Some(&dir.join("bad")), "x").is_err());
        std::fs::remove_dir_all(&dir).expect("clean");
        assert!(matches(&a, &a.clone()) && !matches(&a, &b) && !matches(&a, ""));
    }
}
