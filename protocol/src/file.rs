//! Files written whole. One replaced whole: written beside itself (`<name>.tmp`), flushed to the disk, then renamed
//! into place, so a reader (a resumed run, another process, the machine after a power cut) sees
//! the old file or the new one, never half of one.

use std::io::Write;
use std::path::Path;

/// Writes `bytes` to `path` through `<path>.tmp`, fsynced and renamed into place. On failure (a
/// full disk) the temp file is removed and `path` is as it was.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    let mut tmp = path.as_os_str().to_owned();
    tmp.push(".tmp");
    let write = || -> std::io::Result<()> {
        let mut f = std::fs::File::create(&tmp)?;
        f.write_all(bytes)?;
        f.sync_all()?;
        std::fs::rename(&tmp, path)
    };
    write().inspect_err(|_| {
        let _ = std::fs::remove_file(&tmp);
    })
}

/// A file that grows by whole records (a metrics row, a TensorBoard event): each [`Appender::
/// append`] goes in whole or not at all; one that fails (a full disk) is cut off again, so the
/// file always ends with a whole record and a later append continues after it.
pub struct Appender {
    file: std::fs::File,
    /// The file's length after its last whole record.
    len: u64,
}

impl Appender {
    /// A new, empty file at `path` (an existing one is emptied).
    pub fn create(path: &Path) -> std::io::Result<Appender> {
        Ok(Appender {
            file: std::fs::File::create(path)?,
            len: 0,
        })
    }

    /// The file at `path`, appended to after what it holds.
    pub fn open(path: &Path) -> std::io::Result<Appender> {
        let file = std::fs::OpenOptions::new().append(true).open(path)?;
        let len = file.metadata()?.len();
        Ok(Appender { file, len })
    }

    pub fn append(&mut self, record: &[u8]) -> std::io::Result<()> {
        use std::io::Seek;
        if let Err(e) = self.file.write_all(record) {
            let _ = self.file.set_len(self.len);
            let _ = self.file.seek(std::io::SeekFrom::Start(self.len));
            return Err(e);
        }
        self.len += record.len() as u64;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn the_file_is_replaced_whole_and_no_temp_is_left() {
        let dir = std::env::temp_dir().join(format!("ppo-file-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("dir");
        let path = dir.join("state.json");
        std::fs::write(&path, b"old").expect("old");
        super::write_atomic(&path, b"new").expect("write");
        assert_eq!(std::fs::read(&path).expect("read"), b"new");
        assert!(!dir.join("state.json.tmp").exists());
        let _ = std::fs::remove_dir_all(&dir);
    }
}
