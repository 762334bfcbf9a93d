//! Safe unpacking of uploaded scene archives (tar or zip) into a fresh folder.
//!
//! An upload is untrusted: names may try to escape the destination (`../x`, `/etc/x`, `C:\x`),
//! entries may be links or device files, and sizes in zip headers may lie. So every name is
//! checked before anything is written, only plain files and folders are created (never a link,
//! never with the archive's permissions), limits count the bytes actually decompressed, and any
//! failure removes the whole destination, so no half-unpacked scene is left behind.

use std::collections::HashSet;
use std::fs::{self, File};
use std::io::{self, Read, Seek, Write};
use std::path::{Path, PathBuf};

use axum::http::StatusCode;

/// The archive formats `POST /v1/scenes` accepts.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ArchiveKind {
    Tar,
    Zip,
}

impl ArchiveKind {
    /// The kind a `Content-Type` names; parameters (`; charset=...`) and case are ignored.
    pub fn from_content_type(content_type: &str) -> Option<Self> {
        let mime = content_type.split(';').next().unwrap_or_default().trim();
        match mime.to_ascii_lowercase().as_str() {
            "application/x-tar" | "application/tar" => Some(Self::Tar),
            "application/zip" | "application/x-zip-compressed" => Some(Self::Zip),
            _ => None,
        }
    }

    /// The kind the first bytes show: a zip local header or empty-archive record, or the ustar
    /// magic (POSIX and GNU) at offset 257 of a tar header.
    pub fn sniff(head: &[u8]) -> Option<Self> {
        if head.starts_with(b"PK\x03\x04") || head.starts_with(b"PK\x05\x06") {
            Some(Self::Zip)
        } else if head.get(257..262) == Some(b"ustar") {
            Some(Self::Tar)
        } else {
            None
        }
    }

    /// Sniffs first, since the bytes are what gets parsed (multipart fields often arrive as
    /// `application/octet-stream`); the content type decides only for pre-POSIX tars, which
    /// carry no magic.
    pub fn detect(content_type: Option<&str>, head: &[u8]) -> Option<Self> {
        Self::sniff(head).or_else(|| content_type.and_then(Self::from_content_type))
    }
}

/// Bounds on what one archive may unpack to. The defaults fit RGB-D captures: a 7-Scenes or
/// 12-Scenes scene is a few GB in tens of thousands of files (three per frame), none near
/// 256 MiB, a few levels deep.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Limits {
    /// Decompressed bytes of all files together.
    pub max_total_bytes: u64,
    /// Entries of any kind (files and folders), so a flood of empty entries is bounded too.
    pub max_files: usize,
    /// Decompressed bytes of one file.
    pub max_file_bytes: u64,
    /// Path components of one entry, its own name included.
    pub max_depth: usize,
}

impl Default for Limits {
    fn default() -> Self {
        Self {
            max_total_bytes: 4 << 30,
            max_files: 100_000,
            max_file_bytes: 256 << 20,
            max_depth: 16,
        }
    }
}

/// What [`unpack`] wrote.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Unpacked {
    /// The folder holding the scene: the archive's one top-level folder if it has exactly one
    /// (the usual `tar cf scene.tar scene/`), else the destination itself.
    pub root: PathBuf,
    /// Plain files written.
    pub files: usize,
    /// Bytes written, all files together.
    pub bytes: u64,
}

/// Why an archive was refused. Entry names are quoted with `{:?}` so that control characters
/// in a hostile name cannot forge log lines or messages.
#[derive(Debug, thiserror::Error)]
pub enum ArchiveError {
    #[error("archive is corrupt or truncated: {0}")]
    Corrupt(String),
    #[error("archive entry {entry:?}: name is not UTF-8, is empty or contains NUL")]
    BadName { entry: String },
    #[error("archive entry {entry:?} points outside the scene folder")]
    PathEscape { entry: String },
    #[error("archive entry {entry:?} is a symbolic or hard link; links are not accepted")]
    Link { entry: String },
    #[error("archive entry {entry:?} is a device, FIFO or other special file")]
    SpecialFile { entry: String },
    #[error("archive entry {entry:?} appears twice or clashes with another entry")]
    Duplicate { entry: String },
    #[error("archive entry {entry:?}: {what} is not supported")]
    Unsupported { entry: String, what: String },
    #[error("archive entry {entry:?} is nested more than {limit} levels deep")]
    TooDeep { entry: String, limit: usize },
    #[error("archive has more than {limit} entries")]
    TooManyFiles { limit: usize },
    #[error("archive unpacks to more than {limit} bytes")]
    TooLarge { limit: u64 },
    #[error("archive entry {entry:?} unpacks to more than {limit} bytes")]
    FileTooLarge { entry: String, limit: u64 },
    #[error("archive holds no files")]
    Empty,
    #[error("writing {}: {source}", path.display())]
    Io { path: PathBuf, source: io::Error },
}

impl ArchiveError {
    /// The HTTP status for this fault: 413 for a limit, 500 for our own disk, 400 for the rest
    /// (the upload is malformed or hostile).
    pub fn status(&self) -> StatusCode {
        match self {
            Self::TooManyFiles { .. } | Self::TooLarge { .. } | Self::FileTooLarge { .. } => {
                StatusCode::PAYLOAD_TOO_LARGE
            }
            Self::Io { .. } => StatusCode::INTERNAL_SERVER_ERROR,
            _ => StatusCode::BAD_REQUEST,
        }
    }
}

/// Unpacks `reader` into `dest`, which must not exist yet (its parents are created). A body
/// held in memory goes in as `Cursor::new(bytes)`, a spooled upload as a `File`. On error,
/// `dest` is removed again.
pub fn unpack<R: Read + Seek>(
    reader: R,
    kind: ArchiveKind,
    dest: &Path,
    limits: &Limits,
) -> Result<Unpacked, ArchiveError> {
    if let Some(parent) = dest.parent() {
        fs::create_dir_all(parent).map_err(|source| io_at(parent, source))?;
    }
    // `create_dir` fails on anything already there, a symlink included, so nothing the archive
    // writes can be redirected through a link we did not make; inside, we never make one.
    fs::create_dir(dest).map_err(|source| io_at(dest, source))?;
    let mut writer = Writer::new(dest, limits);
    let result = match kind {
        ArchiveKind::Tar => unpack_tar(reader, &mut writer),
        ArchiveKind::Zip => unpack_zip(reader, &mut writer),
    }
    .and_then(|()| writer.finish());
    if result.is_err() {
        // Best effort: the error being reported matters more than a failed clean-up.
        let _ = fs::remove_dir_all(dest);
    }
    result
}

fn unpack_tar(reader: impl Read, writer: &mut Writer) -> Result<(), ArchiveError> {
    use tar::EntryType as T;
    let mut archive = tar::Archive::new(reader);
    // `entries` folds GNU long names and pax headers into the entry that follows them.
    for entry in archive.entries().map_err(|err| corrupt("", err))? {
        let mut entry = entry.map_err(|err| corrupt("", err))?;
        writer.count()?;
        let raw = entry.path_bytes().into_owned();
        let name = lossy(&raw);
        match entry.header().entry_type() {
            T::Regular | T::Continuous => {
                let size = entry.header().size().map_err(|err| corrupt(&name, err))?;
                if let Some(rel) = writer.path(&raw)? {
                    // A tar cut short inside an entry's data reads as a short entry, then as a
                    // clean end; the header's size is exact, so compare against it.
                    if writer.file(&rel, &name, size, &mut entry)? != size {
                        return Err(corrupt(&name, "data ends before the size in its header"));
                    }
                }
            }
            T::Directory => {
                if let Some(rel) = writer.path(&raw)? {
                    writer.dir(&rel, &name)?;
                }
            }
            // Archive-wide metadata, such as the commit id `git archive` writes.
            T::XGlobalHeader => {}
            T::Symlink | T::Link => return Err(ArchiveError::Link { entry: name }),
            T::Char | T::Block | T::Fifo => return Err(ArchiveError::SpecialFile { entry: name }),
            other => {
                return Err(ArchiveError::Unsupported {
                    entry: name,
                    what: format!("tar entry type {other:?}"),
                });
            }
        }
    }
    Ok(())
}

fn unpack_zip<R: Read + Seek>(reader: R, writer: &mut Writer) -> Result<(), ArchiveError> {
    const TYPE_MASK: u32 = 0o170_000;
    const REGULAR: u32 = 0o100_000;
    const DIRECTORY: u32 = 0o040_000;
    const SYMLINK: u32 = 0o120_000;

    let mut archive = zip::ZipArchive::new(reader).map_err(|err| zip_error("", err))?;
    // The reader keeps one of two same-named entries, which would hide the clash from us.
    if archive.has_duplicate_names() {
        return Err(ArchiveError::Corrupt("the zip directory lists a name twice".into()));
    }
    // Cheap refusals from the directory; the byte limits are enforced again while writing,
    // since these sizes are only what the headers claim.
    let limits = writer.limits;
    if archive.len() > limits.max_files {
        return Err(ArchiveError::TooManyFiles { limit: limits.max_files });
    }
    if archive.decompressed_size().is_some_and(|size| size > u128::from(limits.max_total_bytes)) {
        return Err(ArchiveError::TooLarge { limit: limits.max_total_bytes });
    }
    for index in 0..archive.len() {
        writer.count()?;
        let (raw, file_type, is_dir, size) = {
            let meta = archive.by_index_data(index).map_err(|err| zip_error("", err))?;
            let file_type = meta.unix_mode().map_or(0, |mode| mode & TYPE_MASK);
            (
                meta.name_raw().to_vec(),
                file_type,
                meta.is_dir() || file_type == DIRECTORY,
                meta.size(),
            )
        };
        let name = lossy(&raw);
        match file_type {
            SYMLINK => return Err(ArchiveError::Link { entry: name }),
            0 | REGULAR | DIRECTORY => {}
            _ => return Err(ArchiveError::SpecialFile { entry: name }),
        }
        let Some(rel) = writer.path(&raw)? else { continue };
        if is_dir {
            writer.dir(&rel, &name)?;
        } else {
            let mut file = archive.by_index(index).map_err(|err| zip_error(&name, err))?;
            writer.file(&rel, &name, size, &mut file)?;
        }
    }
    Ok(())
}

/// Creates what the entries describe under `dest`, checking names, clashes and limits.
struct Writer<'a> {
    dest: &'a Path,
    limits: &'a Limits,
    entries: usize,
    files: usize,
    bytes: u64,
    file_paths: HashSet<PathBuf>,
    dir_paths: HashSet<PathBuf>,
    buf: Vec<u8>,
}

impl<'a> Writer<'a> {
    fn new(dest: &'a Path, limits: &'a Limits) -> Self {
        Self {
            dest,
            limits,
            entries: 0,
            files: 0,
            bytes: 0,
            file_paths: HashSet::new(),
            dir_paths: HashSet::new(),
            buf: vec![0; 64 << 10],
        }
    }

    /// Counts one more entry against `max_files`.
    fn count(&mut self) -> Result<(), ArchiveError> {
        self.entries += 1;
        if self.entries > self.limits.max_files {
            return Err(ArchiveError::TooManyFiles { limit: self.limits.max_files });
        }
        Ok(())
    }

    /// The entry's path relative to `dest`, or `None` for entries to skip: the archive's own
    /// root (`./`) and macOS resource forks (`__MACOSX/`), which are no part of a scene.
    fn path(&self, raw: &[u8]) -> Result<Option<PathBuf>, ArchiveError> {
        let Some(name) = std::str::from_utf8(raw).ok().filter(|name| !name.contains('\0')) else {
            return Err(ArchiveError::BadName { entry: lossy(raw) });
        };
        let escape = || ArchiveError::PathEscape { entry: name.to_owned() };
        // Backslashes are separators on Windows and drive prefixes make paths absolute there;
        // neither has a place in a scene's file names, so both are refused rather than guessed.
        let drive =
            name.as_bytes().get(..2).is_some_and(|p| p[0].is_ascii_alphabetic() && p[1] == b':');
        if name.starts_with('/') || name.contains('\\') || drive {
            return Err(escape());
        }
        let mut path = PathBuf::new();
        let mut depth = 0;
        for part in name.split('/') {
            match part {
                "" | "." => {}
                ".." => return Err(escape()),
                _ => {
                    path.push(part);
                    depth += 1;
                }
            }
        }
        if depth > self.limits.max_depth {
            return Err(ArchiveError::TooDeep {
                entry: name.to_owned(),
                limit: self.limits.max_depth,
            });
        }
        if path.starts_with("__MACOSX") || depth == 0 {
            return Ok(None);
        }
        Ok(Some(path))
    }

    fn dir(&mut self, rel: &Path, name: &str) -> Result<(), ArchiveError> {
        if rel.ancestors().any(|p| self.file_paths.contains(p)) {
            return Err(ArchiveError::Duplicate { entry: name.to_owned() });
        }
        self.make_dirs(rel)
    }

    /// Writes one plain file and returns its decompressed size.
    fn file(
        &mut self,
        rel: &Path,
        name: &str,
        declared: u64,
        data: &mut dyn Read,
    ) -> Result<u64, ArchiveError> {
        let limits = self.limits;
        let too_large =
            || ArchiveError::FileTooLarge { entry: name.to_owned(), limit: limits.max_file_bytes };
        if declared > limits.max_file_bytes {
            return Err(too_large());
        }
        if self.dir_paths.contains(rel) || rel.ancestors().any(|p| self.file_paths.contains(p)) {
            return Err(ArchiveError::Duplicate { entry: name.to_owned() });
        }
        if let Some(parent) = rel.parent() {
            self.make_dirs(parent)?;
        }
        self.file_paths.insert(rel.to_owned());
        let path = self.dest.join(rel);
        // `create_new` also refuses to open through a symlink, should one ever be there.
        let mut out = File::options()
            .write(true)
            .create_new(true)
            .open(&path)
            .map_err(|source| io_at(&path, source))?;
        let mut written = 0u64;
        loop {
            let n = match data.read(&mut self.buf) {
                Ok(0) => break,
                Ok(n) => n,
                Err(err) if err.kind() == io::ErrorKind::Interrupted => continue,
                Err(err) => return Err(corrupt(name, err)),
            };
            // Checked before writing, so a bomb never puts more than the limits on disk.
            written += n as u64;
            self.bytes += n as u64;
            if written > limits.max_file_bytes {
                return Err(too_large());
            }
            if self.bytes > limits.max_total_bytes {
                return Err(ArchiveError::TooLarge { limit: limits.max_total_bytes });
            }
            out.write_all(&self.buf[..n]).map_err(|source| io_at(&path, source))?;
        }
        self.files += 1;
        Ok(written)
    }

    /// Creates `rel` and its parents under `dest`, remembering them for the clash checks.
    fn make_dirs(&mut self, rel: &Path) -> Result<(), ArchiveError> {
        if rel.as_os_str().is_empty() || self.dir_paths.contains(rel) {
            return Ok(());
        }
        let path = self.dest.join(rel);
        fs::create_dir_all(&path).map_err(|source| io_at(&path, source))?;
        for dir in rel.ancestors().filter(|p| !p.as_os_str().is_empty()) {
            self.dir_paths.insert(dir.to_owned());
        }
        Ok(())
    }

    fn finish(self) -> Result<Unpacked, ArchiveError> {
        if self.files == 0 {
            return Err(ArchiveError::Empty);
        }
        let mut top = fs::read_dir(self.dest).map_err(|source| io_at(self.dest, source))?;
        let root = match (top.next(), top.next()) {
            (Some(Ok(only)), None) if only.file_type().is_ok_and(|t| t.is_dir()) => only.path(),
            _ => self.dest.to_owned(),
        };
        Ok(Unpacked { root, files: self.files, bytes: self.bytes })
    }
}

fn lossy(raw: &[u8]) -> String {
    String::from_utf8_lossy(raw).into_owned()
}

fn io_at(path: &Path, source: io::Error) -> ArchiveError {
    ArchiveError::Io { path: path.to_owned(), source }
}

fn corrupt(entry: &str, err: impl std::fmt::Display) -> ArchiveError {
    if entry.is_empty() {
        ArchiveError::Corrupt(err.to_string())
    } else {
        ArchiveError::Corrupt(format!("entry {entry:?}: {err}"))
    }
}

fn zip_error(entry: &str, err: zip::result::ZipError) -> ArchiveError {
    use zip::result::ZipError as Z;
    match err {
        Z::UnsupportedArchive(_) | Z::CompressionMethodNotSupported(_) | Z::InvalidPassword => {
            ArchiveError::Unsupported { entry: entry.to_owned(), what: err.to_string() }
        }
        _ => corrupt(entry, err),
    }
}
