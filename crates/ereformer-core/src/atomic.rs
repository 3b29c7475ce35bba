//! Outputs appear whole or not at all: everything is written under a hidden temporary name
//! beside the target (`.NAME.partial-XXXXXX`, same folder so the final rename stays on one
//! filesystem and is atomic) and renamed on `finish()`. Dropping a writer without finishing
//! removes the temporary, so an error never leaves a file that looks complete; a process killed
//! outright leaves only the hidden `.partial` name.

use std::fs::File;
use std::path::{Path, PathBuf};

use tempfile::{Builder, TempDir, TempPath};

/// Why an atomic write could not start or finish.
#[derive(Debug, thiserror::Error)]
pub enum AtomicError {
    #[error("{path} exists (use force to replace it)")]
    Exists { path: PathBuf },
    #[error("{path} is not a usable output path (it names no file)")]
    BadPath { path: PathBuf },
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
}

type OutputError = AtomicError;

fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> OutputError + '_ {
    move |source| OutputError::Io {
        path: path.to_owned(),
        source,
    }
}

/// Refuses an existing target unless `force`: checked when a writer opens (fail before any
/// work) and again when it finishes.
pub fn check_target(target: &Path, force: bool) -> Result<(), OutputError> {
    if !force && std::fs::symlink_metadata(target).is_ok() {
        return Err(OutputError::Exists {
            path: target.to_owned(),
        });
    }
    Ok(())
}

fn parent_and_prefix(target: &Path) -> Result<(PathBuf, String), OutputError> {
    let name = target
        .file_name()
        .ok_or_else(|| OutputError::BadPath {
            path: target.to_owned(),
        })?
        .to_string_lossy()
        .into_owned();
    let parent = match target.parent() {
        Some(p) if !p.as_os_str().is_empty() => p.to_owned(),
        _ => PathBuf::from("."),
    };
    Ok((parent, format!(".{name}.partial-")))
}

fn builder(prefix: &str, mode: u32) -> Builder<'_, '_> {
    let mut b = Builder::new();
    b.prefix(prefix);
    // tempfile creates 0600/0700 entries; outputs should get the usual umask-derived mode.
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt;
        b.permissions(std::fs::Permissions::from_mode(mode));
    }
    #[cfg(not(unix))]
    let _ = mode;
    b
}

/// A single output file being written.
pub struct PartialFile {
    temp: TempPath,
    target: PathBuf,
    force: bool,
}

impl PartialFile {
    pub fn create(target: &Path, force: bool) -> Result<(File, Self), OutputError> {
        check_target(target, force)?;
        let (parent, prefix) = parent_and_prefix(target)?;
        let named = builder(&prefix, 0o666)
            .tempfile_in(&parent)
            .map_err(io_err(&parent))?;
        let (file, temp) = named.into_parts();
        Ok((
            file,
            Self {
                temp,
                target: target.to_owned(),
                force,
            },
        ))
    }

    /// Moves the finished temporary onto the target.
    pub fn commit(self) -> Result<PathBuf, OutputError> {
        let target = self.target;
        let result = if self.force {
            self.temp.persist(&target)
        } else {
            // link + unlink: fails, rather than replaces, if the target appeared meanwhile.
            self.temp.persist_noclobber(&target)
        };
        match result {
            Ok(()) => {
                let (parent, _) = parent_and_prefix(&target)?;
                sync_dir(&parent)?;
                Ok(target)
            }
            Err(e) if e.error.kind() == std::io::ErrorKind::AlreadyExists => {
                Err(OutputError::Exists { path: target })
            }
            Err(e) => Err(OutputError::Io {
                path: target,
                source: e.error,
            }),
        }
    }
}

/// An output folder being filled.
pub struct PartialDir {
    dir: TempDir,
    target: PathBuf,
    force: bool,
}

impl PartialDir {
    pub fn create(target: &Path, force: bool) -> Result<Self, OutputError> {
        check_target(target, force)?;
        let (parent, prefix) = parent_and_prefix(target)?;
        let dir = builder(&prefix, 0o777)
            .tempdir_in(&parent)
            .map_err(io_err(&parent))?;
        Ok(Self {
            dir,
            target: target.to_owned(),
            force,
        })
    }

    /// Where files go until [`Self::commit`].
    pub fn path(&self) -> &Path {
        self.dir.path()
    }

    /// Renames the folder onto the target. With `force` an existing target is first moved to a
    /// hidden name and removed after the rename, so a failure leaves the old output in place.
    pub fn commit(self) -> Result<PathBuf, OutputError> {
        let target = self.target;
        let exists = std::fs::symlink_metadata(&target).is_ok();
        if exists && !self.force {
            return Err(OutputError::Exists { path: target });
        }
        let (parent, prefix) = parent_and_prefix(&target)?;
        let trash = if exists {
            let trash = Builder::new()
                .prefix(&prefix.replace(".partial-", ".old-"))
                .tempdir_in(&parent)
                .map_err(io_err(&parent))?;
            let old = trash.path().join("old");
            std::fs::rename(&target, &old).map_err(io_err(&target))?;
            Some((trash, old))
        } else {
            None
        };
        let staged = self.dir.path().to_owned();
        // The files and the folder reach the disk before the rename makes them the output, so
        // a crash after it cannot leave a named output with missing or empty files.
        sync_folder(&staged)?;
        if let Err(source) = std::fs::rename(&staged, &target) {
            if let Some((_, old)) = &trash {
                let _ = std::fs::rename(old, &target);
            }
            return Err(OutputError::Io {
                path: target,
                source,
            });
        }
        // The staged folder now lives at `target`; the TempDir must not delete it.
        let _ = self.dir.keep();
        drop(trash);
        sync_dir(&parent)?;
        Ok(target)
    }
}

/// Syncs every file of a (flat) folder, then the folder itself.
fn sync_folder(dir: &Path) -> Result<(), OutputError> {
    for entry in std::fs::read_dir(dir).map_err(io_err(dir))? {
        let path = entry.map_err(io_err(dir))?.path();
        if path.is_file() {
            File::open(&path)
                .and_then(|f| f.sync_all())
                .map_err(io_err(&path))?;
        }
    }
    sync_dir(dir)
}

/// Syncs a folder's entries (the names in it), where the platform can.
fn sync_dir(dir: &Path) -> Result<(), OutputError> {
    #[cfg(unix)]
    File::open(dir)
        .and_then(|f| f.sync_all())
        .map_err(io_err(dir))?;
    #[cfg(not(unix))]
    let _ = dir;
    Ok(())
}

/// Writes `bytes` to `target` atomically (refusing an existing target unless `force`).
pub fn write_file(target: &Path, bytes: &[u8], force: bool) -> Result<PathBuf, AtomicError> {
    use std::io::Write;
    let (mut file, partial) = PartialFile::create(target, force)?;
    file.write_all(bytes)
        .and_then(|()| file.sync_all())
        .map_err(io_err(target))?;
    drop(file);
    partial.commit()
}
