//! The files the live bridge keeps: the saved state in `state.dir`, and the
//! one atomic writer every file goes through (the status file too).
//!
//! A save is atomic (a temporary file in the same directory, fsync, rename,
//! fsync of the directory), so a crash at any moment leaves the old file or
//! the new one; a state file that is corrupt or of another format version is
//! renamed aside, kept, and the bridge starts fresh.

use std::fs::File;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use crate::core::state::{parse, BridgeState, StateError};

/// The file's name inside `state.dir`.
pub const STATE_FILE: &str = "state.json";

/// Writes the bytes of a file; behind a trait so a test can make it fail
/// half-way, or fail like a full or read-only disk.
pub trait FileWriter: Send + Sync {
    /// # Errors
    /// The write failed.
    fn write_file(&self, file: &mut File, bytes: &[u8]) -> std::io::Result<()>;
}

/// The real thing: all the bytes, then fsync.
pub struct SyncWriter;

impl FileWriter for SyncWriter {
    fn write_file(&self, file: &mut File, bytes: &[u8]) -> std::io::Result<()> {
        file.write_all(bytes)?;
        file.sync_all()
    }
}

/// Writes `bytes` to `path` atomically: a temporary file in the same
/// directory, written and fsynced, renamed over `path`, then the directory
/// fsynced so the rename itself survives a power cut. On any error the
/// temporary file is removed and `path` is untouched.
///
/// # Errors
/// Any step fails.
pub fn write_atomic(path: &Path, bytes: &[u8], writer: &dyn FileWriter) -> std::io::Result<()> {
    let mut tmp = path.as_os_str().to_owned();
    tmp.push(format!(".tmp-{}", std::process::id()));
    let tmp = PathBuf::from(tmp);
    let r = File::create(&tmp)
        .and_then(|mut f| writer.write_file(&mut f, bytes))
        .and_then(|()| std::fs::rename(&tmp, path));
    if let Err(e) = r {
        let _ = std::fs::remove_file(&tmp);
        return Err(e);
    }
    #[cfg(unix)]
    if let Some(dir) = path.parent() {
        let dir = if dir.as_os_str().is_empty() {
            Path::new(".")
        } else {
            dir
        };
        File::open(dir)?.sync_all()?;
    }
    Ok(())
}

/// The state file in a directory.
#[derive(Clone)]
pub struct StateStore {
    dir: PathBuf,
    /// What every save writes with (tests inject faults here).
    writer: Arc<dyn FileWriter>,
}

impl std::fmt::Debug for StateStore {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("StateStore")
            .field("dir", &self.dir)
            .finish()
    }
}

impl StateStore {
    /// The store in `dir`, created if missing.
    ///
    /// # Errors
    /// The directory cannot be created.
    pub fn open(dir: &Path) -> Result<Self, StateError> {
        let store = Self::new(dir, Arc::new(SyncWriter));
        store.create_dir()?;
        Ok(store)
    }

    /// The store in `dir`, writing with `writer`; nothing is touched yet
    /// (every save creates the directory again if it has gone).
    pub fn new(dir: &Path, writer: Arc<dyn FileWriter>) -> Self {
        StateStore {
            dir: dir.to_owned(),
            writer,
        }
    }

    /// Creates the directory if it is missing.
    ///
    /// # Errors
    /// It cannot be created.
    pub fn create_dir(&self) -> Result<(), StateError> {
        std::fs::create_dir_all(&self.dir).map_err(|source| StateError::Io {
            path: self.dir.clone(),
            source,
        })
    }

    pub fn path(&self) -> PathBuf {
        self.dir.join(STATE_FILE)
    }

    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// Writes the overrides set from the ground station, atomically as
    /// every save, beside the state.
    ///
    /// # Errors
    /// Any step of the write fails; the old file is then intact.
    pub fn save_overrides(&self, text: &str) -> Result<(), StateError> {
        self.create_dir()?;
        let path = crate::config::overrides::Overrides::path_in(&self.dir);
        write_atomic(&path, text.as_bytes(), &*self.writer)
            .map_err(|source| StateError::Io { path, source })
    }

    /// Removes the temporary files of saves that a crash (`kill -9`, a
    /// power cut) interrupted, so they do not pile up in the directory;
    /// returns how many. Best effort: one that cannot be removed is left.
    pub fn remove_stale_temps(&self) -> usize {
        let Ok(entries) = std::fs::read_dir(&self.dir) else {
            return 0;
        };
        let prefix = format!("{STATE_FILE}.tmp-");
        let ours = format!("{prefix}{}", std::process::id());
        entries
            .flatten()
            .filter(|e| {
                let name = e.file_name();
                let name = name.to_string_lossy();
                name.starts_with(&prefix) && name != ours
            })
            .filter(|e| std::fs::remove_file(e.path()).is_ok())
            .count()
    }

    /// Reads the saved state: `Ok(None)` when there is none.
    ///
    /// # Errors
    /// The file cannot be read, is corrupt or of another version.
    pub fn load(&self) -> Result<Option<BridgeState>, StateError> {
        let path = self.path();
        let text = match std::fs::read_to_string(&path) {
            Ok(t) => t,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
            Err(e) if e.kind() == std::io::ErrorKind::InvalidData => {
                return Err(StateError::Corrupt {
                    path,
                    message: e.to_string(),
                })
            }
            Err(source) => return Err(StateError::Io { path, source }),
        };
        parse(&path, &text).map(Some)
    }

    /// Renames the state file aside (`state.json.corrupt-<unix s>`), kept for
    /// a person to look at, and returns the new name.
    ///
    /// # Errors
    /// The rename fails.
    pub fn set_aside(&self, why: &StateError) -> Result<PathBuf, StateError> {
        let t = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map(|d| d.as_secs())
            .unwrap_or(0);
        let to = self
            .dir
            .join(format!("{STATE_FILE}.{}-{t}", why.aside_tag()));
        let from = self.path();
        std::fs::rename(&from, &to).map_err(|source| StateError::Io { path: from, source })?;
        Ok(to)
    }

    /// Saves `state` atomically, creating the directory again if it was
    /// deleted.
    ///
    /// # Errors
    /// Serialising or any step of the write fails; the old file is then intact.
    pub fn save(&self, state: &BridgeState) -> Result<(), StateError> {
        self.save_with(state, &*self.writer)
    }

    /// [`StateStore::save`] with the given writer (tests inject failures).
    ///
    /// # Errors
    /// As [`StateStore::save`].
    pub fn save_with(
        &self,
        state: &BridgeState,
        writer: &dyn FileWriter,
    ) -> Result<(), StateError> {
        self.create_dir()?;
        let path = self.path();
        let mut bytes = serde_json::to_vec(state).map_err(|e| StateError::Corrupt {
            path: path.clone(),
            message: e.to_string(),
        })?;
        bytes.push(b'\n');
        write_atomic(&path, &bytes, writer).map_err(|source| StateError::Io { path, source })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::core::state::FORMAT_VERSION;
    use crate::estimator::compensator::raw::RawModel;
    use crate::estimator::compensator::ModelState;
    use crate::estimator::readiness::{Readiness, ReadinessConfig};
    use crate::estimator::samples::CompassId;

    fn state() -> BridgeState {
        BridgeState {
            version: FORMAT_VERSION,
            saved_unix_s: 1.7e9,
            system_id: Some(1),
            compass: Some(CompassId::RawImu),
            model: ModelState::Raw(RawModel::default()),
            readiness: Readiness::new(&ReadinessConfig::default()),
            position: Some((47.1, 8.2, 400.0)),
            earth: None,
            reset_counter: 3,
            compass_params: [("COMPASS_OFS_X".to_string(), 12.5)].into(),
        }
    }

    /// Writes half the bytes, then fails: a disk that filled up.
    struct HalfThenFail;
    impl FileWriter for HalfThenFail {
        fn write_file(&self, file: &mut File, bytes: &[u8]) -> std::io::Result<()> {
            file.write_all(&bytes[..bytes.len() / 2])?;
            Err(std::io::Error::other("disk full"))
        }
    }

    #[test]
    fn given_a_good_file_when_a_save_fails_half_way_then_the_good_file_stays() {
        let dir = tempfile::tempdir().unwrap();
        let store = StateStore::open(dir.path()).unwrap();
        store.save(&state()).unwrap();
        let mut newer = state();
        newer.reset_counter = 9;
        let e = store.save_with(&newer, &HalfThenFail).unwrap_err();
        assert!(e.to_string().contains("disk full"), "{e}");
        assert_eq!(store.load().unwrap(), Some(state()));
        let names: Vec<_> = std::fs::read_dir(dir.path())
            .unwrap()
            .map(|e| e.unwrap().file_name())
            .collect();
        assert_eq!(names, vec![STATE_FILE], "no temporary file left");
        store.save(&newer).unwrap();
        assert_eq!(store.load().unwrap(), Some(newer));
    }

    #[test]
    fn corrupt_and_other_versions_are_told_apart_and_set_aside() {
        let dir = tempfile::tempdir().unwrap();
        let store = StateStore::open(dir.path()).unwrap();
        assert!(store.load().unwrap().is_none());
        std::fs::write(store.path(), "{\"version\": 1, \"model\": ").unwrap();
        let e = store.load().unwrap_err();
        assert!(matches!(e, StateError::Corrupt { .. }), "{e}");
        let aside = store.set_aside(&e).unwrap();
        assert!(aside.to_string_lossy().contains("state.json.corrupt-"));
        assert!(aside.exists() && !store.path().exists());
        std::fs::write(store.path(), "{\"version\": 99}").unwrap();
        let e = store.load().unwrap_err();
        assert!(matches!(e, StateError::Version { found: 99, .. }), "{e}");
        std::fs::write(store.path(), [0xff, 0xfe, 0x00]).unwrap();
        assert!(matches!(
            store.load().unwrap_err(),
            StateError::Corrupt { .. }
        ));
    }
}
