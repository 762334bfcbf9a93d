//! Archive unpacking: honest tar and zip uploads unpack to the same tree, and every hostile or
//! broken one is refused with the right error and leaves nothing behind.

use std::collections::BTreeMap;
use std::io::{Cursor, Write};
use std::path::Path;

use ofvl_server::archive::{ArchiveError, ArchiveKind, Limits, unpack};
use rand::{RngCore, SeedableRng};
use tar::{EntryType, Header};
use zip::write::SimpleFileOptions;

/// A tiny scene in the 7-Scenes layout.
fn scene() -> Vec<(&'static str, Vec<u8>)> {
    vec![
        ("scene/seq-01/frame-000000.color.png", b"\x89PNG fake color".to_vec()),
        ("scene/seq-01/frame-000000.depth.png", vec![7; 3000]),
        ("scene/seq-01/frame-000000.pose.txt", b"1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n".to_vec()),
        ("scene/TrainSplit.txt", b"sequence1\n".to_vec()),
    ]
}

fn tar_of(files: &[(&str, Vec<u8>)]) -> Vec<u8> {
    let mut builder = tar::Builder::new(Vec::new());
    for (name, data) in files {
        let mut header = Header::new_gnu();
        header.set_size(data.len() as u64);
        header.set_mode(0o644);
        builder.append_data(&mut header, name, data.as_slice()).unwrap();
    }
    builder.into_inner().unwrap()
}

/// Appends an entry with `name` written straight into the header, bypassing the checks of
/// `Header::set_path` so that hostile names can be built.
fn raw_entry(builder: &mut tar::Builder<Vec<u8>>, name: &[u8], kind: EntryType, data: &[u8]) {
    let mut header = Header::new_gnu();
    header.as_old_mut().name[..name.len()].copy_from_slice(name);
    header.set_entry_type(kind);
    header.set_size(data.len() as u64);
    header.set_mode(0o644);
    header.set_cksum();
    builder.append(&header, data).unwrap();
}

fn raw_tar(entries: &[(&[u8], EntryType, &[u8])]) -> Vec<u8> {
    let mut builder = tar::Builder::new(Vec::new());
    for &(name, kind, data) in entries {
        raw_entry(&mut builder, name, kind, data);
    }
    builder.into_inner().unwrap()
}

fn zip_of(files: &[(&str, Vec<u8>)]) -> Vec<u8> {
    let mut writer = zip::ZipWriter::new(Cursor::new(Vec::new()));
    let options = SimpleFileOptions::default().compression_method(zip::CompressionMethod::Deflated);
    for (name, data) in files {
        writer.start_file(*name, options).unwrap();
        writer.write_all(data).unwrap();
    }
    writer.finish().unwrap().into_inner()
}

/// Every file under `dir`, by `/`-joined path relative to it.
fn tree(dir: &Path) -> BTreeMap<String, Vec<u8>> {
    fn walk(base: &Path, dir: &Path, out: &mut BTreeMap<String, Vec<u8>>) {
        for entry in std::fs::read_dir(dir).unwrap() {
            let path = entry.unwrap().path();
            if path.is_dir() {
                walk(base, &path, out);
            } else {
                let rel = path.strip_prefix(base).unwrap().to_str().unwrap().to_owned();
                out.insert(rel, std::fs::read(&path).unwrap());
            }
        }
    }
    let mut out = BTreeMap::new();
    walk(dir, dir, &mut out);
    out
}

/// Unpacks `bytes`, expecting a refusal that leaves nothing at all in the parent folder.
fn refused(bytes: &[u8], kind: ArchiveKind, limits: &Limits) -> ArchiveError {
    let tmp = tempfile::tempdir().unwrap();
    let dest = tmp.path().join("upload");
    let err = unpack(Cursor::new(bytes), kind, &dest, limits).expect_err("archive accepted");
    assert!(!dest.exists(), "{err}: destination left behind");
    assert_eq!(std::fs::read_dir(tmp.path()).unwrap().count(), 0, "{err}: files left behind");
    err
}

#[test]
fn tar_and_zip_unpack_the_same_scene() {
    let files = scene();
    let expected: BTreeMap<_, _> = files.iter().map(|(n, d)| (n.to_string(), d.clone())).collect();
    let total: u64 = files.iter().map(|(_, d)| d.len() as u64).sum();
    for (kind, bytes) in [(ArchiveKind::Tar, tar_of(&files)), (ArchiveKind::Zip, zip_of(&files))] {
        assert_eq!(ArchiveKind::sniff(&bytes), Some(kind));
        let tmp = tempfile::tempdir().unwrap();
        let dest = tmp.path().join("new").join("upload");
        let unpacked = unpack(Cursor::new(&bytes), kind, &dest, &Limits::default()).unwrap();
        assert_eq!(unpacked.root, dest.join("scene"), "{kind:?}");
        assert_eq!((unpacked.files, unpacked.bytes), (files.len(), total), "{kind:?}");
        assert_eq!(tree(&dest), expected, "{kind:?}");
    }
}

#[test]
fn root_is_the_one_top_level_folder_or_else_dest() {
    let tmp = tempfile::tempdir().unwrap();
    // `tar -C scene .` writes `./` names and a `./` entry for the root itself.
    let dotted = raw_tar(&[
        (b"./", EntryType::Directory, b""),
        (b"./scene/", EntryType::Directory, b""),
        (b"./scene/a.txt", EntryType::Regular, b"a"),
    ]);
    let dest = tmp.path().join("dotted");
    let unpacked = unpack(Cursor::new(dotted), ArchiveKind::Tar, &dest, &Limits::default());
    assert_eq!(unpacked.unwrap().root, dest.join("scene"));

    let flat = zip_of(&[("rgb/a.png", b"a".to_vec()), ("poses.txt", b"p".to_vec())]);
    let dest = tmp.path().join("flat");
    let unpacked = unpack(Cursor::new(flat), ArchiveKind::Zip, &dest, &Limits::default());
    assert_eq!(unpacked.unwrap().root, dest);

    // macOS resource forks are skipped, so they do not hide the one real folder.
    let mac = zip_of(&[("scene/a.png", b"a".to_vec()), ("__MACOSX/scene/._a.png", b"x".to_vec())]);
    let dest = tmp.path().join("mac");
    let unpacked = unpack(Cursor::new(mac), ArchiveKind::Zip, &dest, &Limits::default()).unwrap();
    assert_eq!((unpacked.root, unpacked.files), (dest.join("scene"), 1));
}

#[test]
fn path_escapes_are_refused() {
    let limits = Limits::default();
    for name in [&b"../evil"[..], b"scene/../../evil", b"/etc/x", b"..\\evil", b"C:/evil"] {
        let tar = raw_tar(&[
            (b"scene/ok.txt", EntryType::Regular, b"ok"),
            (name, EntryType::Regular, b"x"),
        ]);
        let err = refused(&tar, ArchiveKind::Tar, &limits);
        assert!(matches!(err, ArchiveError::PathEscape { .. }), "tar {name:?}: {err}");
    }
    for name in ["../evil", "/etc/x", "scene\\..\\..\\evil", "C:\\evil", "scene/./../../evil"] {
        let zip = zip_of(&[("scene/ok.txt", b"ok".to_vec()), (name, b"x".to_vec())]);
        let err = refused(&zip, ArchiveKind::Zip, &limits);
        assert!(matches!(err, ArchiveError::PathEscape { .. }), "zip {name:?}: {err}");
    }
    // A `..` that stays inside is still refused: it has no use in a scene.
    let tar = raw_tar(&[(b"scene/a/../b.txt", EntryType::Regular, b"x")]);
    assert!(matches!(refused(&tar, ArchiveKind::Tar, &limits), ArchiveError::PathEscape { .. }));
}

#[test]
fn bad_names_are_refused() {
    let tar = raw_tar(&[(b"scene/\xff.png", EntryType::Regular, b"x")]);
    let err = refused(&tar, ArchiveKind::Tar, &Limits::default());
    assert!(matches!(err, ArchiveError::BadName { .. }), "{err}");
    let zip = zip_of(&[("scene/a\0.png", b"x".to_vec())]);
    let err = refused(&zip, ArchiveKind::Zip, &Limits::default());
    assert!(matches!(err, ArchiveError::BadName { .. }), "{err}");
}

#[test]
fn links_and_special_files_are_refused() {
    let limits = Limits::default();
    let mut builder = tar::Builder::new(Vec::new());
    raw_entry(&mut builder, b"scene/a.txt", EntryType::Regular, b"a");
    let mut header = Header::new_gnu();
    header.set_entry_type(EntryType::Symlink);
    header.set_size(0);
    builder.append_link(&mut header, "scene/passwd", "/etc/passwd").unwrap();
    let symlink = builder.into_inner().unwrap();
    let err = refused(&symlink, ArchiveKind::Tar, &limits);
    assert!(matches!(&err, ArchiveError::Link { entry } if entry == "scene/passwd"), "{err}");

    let mut builder = tar::Builder::new(Vec::new());
    raw_entry(&mut builder, b"scene/a.txt", EntryType::Regular, b"a");
    let mut header = Header::new_gnu();
    header.set_entry_type(EntryType::Link);
    header.set_size(0);
    builder.append_link(&mut header, "scene/b.txt", "scene/a.txt").unwrap();
    let hard_link = builder.into_inner().unwrap();
    let err = refused(&hard_link, ArchiveKind::Tar, &limits);
    assert!(matches!(err, ArchiveError::Link { .. }), "{err}");

    let mut writer = zip::ZipWriter::new(Cursor::new(Vec::new()));
    writer.add_symlink("scene/passwd", "/etc/passwd", SimpleFileOptions::default()).unwrap();
    let zip = writer.finish().unwrap().into_inner();
    let err = refused(&zip, ArchiveKind::Zip, &limits);
    assert!(matches!(err, ArchiveError::Link { .. }), "{err}");

    for kind in [EntryType::Fifo, EntryType::Char, EntryType::Block] {
        let tar = raw_tar(&[(b"scene/dev", kind, b"")]);
        let err = refused(&tar, ArchiveKind::Tar, &limits);
        assert!(matches!(err, ArchiveError::SpecialFile { .. }), "{kind:?}: {err}");
    }
}

#[test]
fn duplicates_and_clashes_are_refused() {
    let limits = Limits::default();
    let twice = raw_tar(&[
        (b"scene/a.txt", EntryType::Regular, b"first"),
        (b"scene/a.txt", EntryType::Regular, b"second"),
    ]);
    let under_a_file = raw_tar(&[
        (b"scene/a", EntryType::Regular, b"file"),
        (b"scene/a/b.txt", EntryType::Regular, b"below it"),
    ]);
    let dir_over_file = raw_tar(&[
        (b"scene/a", EntryType::Regular, b"file"),
        (b"scene/a/", EntryType::Directory, b""),
    ]);
    for tar in [twice, under_a_file, dir_over_file] {
        let err = refused(&tar, ArchiveKind::Tar, &limits);
        assert!(matches!(err, ArchiveError::Duplicate { .. }), "{err}");
    }
    // Different names in the zip directory, the same path once normalised.
    let zip = zip_of(&[("scene/a.txt", b"1".to_vec()), ("scene//./a.txt", b"2".to_vec())]);
    let err = refused(&zip, ArchiveKind::Zip, &limits);
    assert!(matches!(err, ArchiveError::Duplicate { .. }), "{err}");
}

#[test]
fn zip_bombs_are_stopped_by_the_bytes_written() {
    let limits = Limits { max_file_bytes: 1 << 20, max_total_bytes: 2 << 20, ..Limits::default() };
    // 4 MiB of zeros compress to a few kB.
    let bomb = zip_of(&[("scene/bomb.bin", vec![0; 4 << 20])]);
    assert!(bomb.len() < 64 << 10);
    let roomy = Limits { max_total_bytes: 64 << 20, ..limits };
    let err = refused(&bomb, ArchiveKind::Zip, &roomy);
    assert!(matches!(err, ArchiveError::FileTooLarge { limit, .. } if limit == 1 << 20), "{err}");
    let err = refused(&bomb, ArchiveKind::Zip, &limits);
    assert!(matches!(err, ArchiveError::TooLarge { limit } if limit == 2 << 20), "{err}");

    // Bombs whose headers claim one byte per file pass the checks on declared sizes; the zip
    // reader refuses to decompress past a declared size, and our own count of bytes written
    // stands behind it.
    let mut liar = bomb.clone();
    patch_zip_sizes(&mut liar, 1);
    let spread = ["scene/a", "scene/b", "scene/c"].map(|name| (name, vec![0; 1 << 20]));
    let mut spread_liar = zip_of(&spread);
    patch_zip_sizes(&mut spread_liar, 1);
    for (bytes, limits) in [(liar, roomy), (spread_liar, limits)] {
        let err = refused(&bytes, ArchiveKind::Zip, &limits);
        assert!(matches!(&err, ArchiveError::Corrupt(m) if m.contains("declared")), "{err}");
    }

    // A tar's sizes are exact: its header refuses a large file before anything is written, and
    // the running count of bytes written refuses a total over the limit.
    let tar = tar_of(&[("scene/big.bin", vec![0; (1 << 20) + 1])]);
    let err = refused(&tar, ArchiveKind::Tar, &limits);
    assert!(matches!(err, ArchiveError::FileTooLarge { .. }), "{err}");
    let err = refused(&tar_of(&spread), ArchiveKind::Tar, &limits);
    assert!(matches!(err, ArchiveError::TooLarge { limit } if limit == 2 << 20), "{err}");
}

/// Overwrites the uncompressed size in every local and central header of a zip.
fn patch_zip_sizes(zip: &mut [u8], size: u32) {
    for at in 0..zip.len().saturating_sub(4) {
        let offset = match &zip[at..at + 4] {
            b"PK\x03\x04" => 22,
            b"PK\x01\x02" => 24,
            _ => continue,
        };
        zip[at + offset..at + offset + 4].copy_from_slice(&size.to_le_bytes());
    }
}

#[test]
fn too_many_or_too_deep_entries_are_refused() {
    let limits = Limits { max_files: 5, max_depth: 4, ..Limits::default() };
    let names = ["scene/0", "scene/1", "scene/2", "scene/3", "scene/4", "scene/5"];
    let six: Vec<_> = names.iter().map(|name| (*name, b"x".to_vec())).collect();
    for (kind, bytes) in [(ArchiveKind::Tar, tar_of(&six)), (ArchiveKind::Zip, zip_of(&six))] {
        let err = refused(&bytes, kind, &limits);
        assert!(matches!(err, ArchiveError::TooManyFiles { limit: 5 }), "{kind:?}: {err}");
    }
    let deep = vec![("scene/a/b/c/d.txt", b"x".to_vec())];
    for (kind, bytes) in [(ArchiveKind::Tar, tar_of(&deep)), (ArchiveKind::Zip, zip_of(&deep))] {
        let err = refused(&bytes, kind, &limits);
        assert!(matches!(err, ArchiveError::TooDeep { limit: 4, .. }), "{kind:?}: {err}");
    }
}

#[test]
fn truncated_and_random_bytes_are_refused() {
    let limits = Limits::default();
    let tar = tar_of(&scene());
    let zip = zip_of(&scene());
    // Inside the depth image's data (which starts after two headers and the color file's
    // block), inside a header, and a zip without its central directory.
    for cut in [3 * 512 + 1000, 2 * 512 + 100] {
        let err = refused(&tar[..cut], ArchiveKind::Tar, &limits);
        assert!(matches!(err, ArchiveError::Corrupt(_)), "tar cut at {cut}: {err}");
    }
    let err = refused(&zip[..zip.len() - 30], ArchiveKind::Zip, &limits);
    assert!(matches!(err, ArchiveError::Corrupt(_)), "zip: {err}");

    let mut noise = vec![0; 8192];
    rand_chacha::ChaCha8Rng::seed_from_u64(6).fill_bytes(&mut noise);
    assert_eq!(ArchiveKind::sniff(&noise), None);
    for kind in [ArchiveKind::Tar, ArchiveKind::Zip] {
        let err = refused(&noise, kind, &limits);
        assert!(matches!(err, ArchiveError::Corrupt(_)), "{kind:?}: {err}");
    }
    // An archive with only folders (or nothing) is no scene.
    let dirs = raw_tar(&[(b"scene/", EntryType::Directory, b"")]);
    assert!(matches!(refused(&dirs, ArchiveKind::Tar, &limits), ArchiveError::Empty));
    assert!(matches!(refused(&zip_of(&[]), ArchiveKind::Zip, &limits), ArchiveError::Empty));
}

#[test]
fn an_existing_destination_is_refused_and_left_alone() {
    let tmp = tempfile::tempdir().unwrap();
    let tar = tar_of(&scene());
    let dest = tmp.path().join("upload");
    std::fs::create_dir(&dest).unwrap();
    std::fs::write(dest.join("keep.txt"), b"mine").unwrap();
    let err = unpack(Cursor::new(&tar), ArchiveKind::Tar, &dest, &Limits::default()).unwrap_err();
    assert!(matches!(err, ArchiveError::Io { .. }), "{err}");
    assert_eq!(std::fs::read(dest.join("keep.txt")).unwrap(), b"mine");

    // A symlink planted where the scene should go is not followed.
    let elsewhere = tmp.path().join("elsewhere");
    std::fs::create_dir(&elsewhere).unwrap();
    let link = tmp.path().join("link");
    std::os::unix::fs::symlink(&elsewhere, &link).unwrap();
    assert!(unpack(Cursor::new(&tar), ArchiveKind::Tar, &link, &Limits::default()).is_err());
    assert_eq!(std::fs::read_dir(&elsewhere).unwrap().count(), 0);
    assert!(link.symlink_metadata().unwrap().file_type().is_symlink());
}

#[test]
fn kinds_come_from_content_types_and_magic_bytes() {
    use ArchiveKind::{Tar, Zip};
    for (content_type, kind) in [
        ("application/x-tar", Some(Tar)),
        ("application/tar", Some(Tar)),
        ("Application/Zip; charset=binary", Some(Zip)),
        ("application/x-zip-compressed", Some(Zip)),
        ("application/octet-stream", None),
        ("image/png", None),
    ] {
        assert_eq!(ArchiveKind::from_content_type(content_type), kind, "{content_type}");
    }
    let tar = tar_of(&scene());
    let zip = zip_of(&scene());
    assert_eq!(ArchiveKind::detect(Some("application/octet-stream"), &tar), Some(Tar));
    assert_eq!(ArchiveKind::detect(Some("application/x-tar"), &zip), Some(Zip));
    assert_eq!(ArchiveKind::detect(Some("application/x-tar"), b"v7 tar, no magic"), Some(Tar));
    assert_eq!(ArchiveKind::detect(None, b"not an archive"), None);
}

#[test]
fn errors_map_to_http_statuses() {
    use axum::http::StatusCode;
    let limit = ArchiveError::TooLarge { limit: 1 };
    let hostile = ArchiveError::PathEscape { entry: "../evil".into() };
    assert_eq!(limit.status(), StatusCode::PAYLOAD_TOO_LARGE);
    assert_eq!(hostile.status(), StatusCode::BAD_REQUEST);
    assert_eq!(hostile.to_string(), r#"archive entry "../evil" points outside the scene folder"#);
}
