//! Damaged inputs give a named error, never a panic, and never leave an output file.

mod common;

use std::path::Path;
use std::process::Command;

use common::{zip_bytes, zip_members};
use cvrecon_model::model::StorageDtype;
use cvrecon_tools::{convert, Checkpoint, ConvertError};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};

fn convert_bytes(bytes: &[u8]) -> Result<(), ConvertError> {
    let ckpt = Checkpoint::from_bytes(Path::new("model.ckpt"), bytes)?;
    convert(&ckpt, StorageDtype::F16).map(|_| ())
}

/// Replaces `data.pkl` and rewrites the archive with fresh CRCs, so only the pickle is damaged.
fn with_pickle(members: &[(String, Vec<u8>)], pkl: Vec<u8>) -> Vec<u8> {
    let mut members = members.to_vec();
    for m in &mut members {
        if m.0.ends_with("data.pkl") {
            m.1 = pkl.clone();
        }
    }
    zip_bytes(&members)
}

fn pickle_of(members: &[(String, Vec<u8>)]) -> Vec<u8> {
    members
        .iter()
        .find(|m| m.0.ends_with("/data.pkl"))
        .map(|m| m.1.clone())
        .expect("data.pkl")
}

#[test]
fn truncated_checkpoints_are_named_errors() {
    let path = require_case_a!();
    let bytes = std::fs::read(&path).expect("read");
    for len in [
        0,
        3,
        100,
        4096,
        bytes.len() / 2,
        bytes.len() - 23,
        bytes.len() - 1,
    ] {
        match convert_bytes(&bytes[..len]) {
            Err(ConvertError::CorruptArchive { .. }) | Err(ConvertError::NotACheckpoint { .. }) => {
            }
            other => panic!("truncated to {len}: {other:?}"),
        }
    }
}

#[test]
fn rezipped_checkpoint_still_converts() {
    let path = require_case_a!();
    let members = zip_members(&std::fs::read(&path).expect("read"));
    convert_bytes(&zip_bytes(&members)).expect("a faithful rewrite converts");
}

#[test]
fn flipped_pickle_bytes_are_named_errors() {
    let path = require_case_a!();
    let members = zip_members(&std::fs::read(&path).expect("read"));
    let pkl = pickle_of(&members);

    // An invalid opcode right after PROTO.
    let mut bad = pkl.clone();
    bad[2] = 0xff;
    match convert_bytes(&with_pickle(&members, bad)) {
        Err(ConvertError::CorruptPickle { member, source, .. }) => {
            assert_eq!(member, "archive/data.pkl");
            assert_eq!(source.offset, 2);
        }
        other => panic!("{other:?}"),
    }
    // Cut short.
    match convert_bytes(&with_pickle(&members, pkl[..pkl.len() / 3].to_vec())) {
        Err(ConvertError::CorruptPickle { .. }) => {}
        other => panic!("{other:?}"),
    }
    // A renamed state-dict key.
    let key = b"cvrecon.cnn2d.conv0.0.weight";
    let at = pkl.windows(key.len()).position(|w| w == key).expect("key");
    let mut renamed = pkl.clone();
    renamed[at + key.len() - 1] = b'X';
    match convert_bytes(&with_pickle(&members, renamed)) {
        Err(ConvertError::MissingTensor { name }) => assert_eq!(name, "cnn2d.conv0.0.weight"),
        other => panic!("{other:?}"),
    }

    // Random flips anywhere in the pickle: each is either harmless or a named error.
    let mut rng = StdRng::seed_from_u64(11);
    let mut failures = 0;
    for _ in 0..100 {
        let mut flipped = pkl.clone();
        for _ in 0..rng.random_range(1..4) {
            let i = rng.random_range(0..flipped.len());
            flipped[i] ^= 1 << rng.random_range(0..8);
        }
        if let Err(e) = convert_bytes(&with_pickle(&members, flipped)) {
            assert!(!e.to_string().is_empty());
            failures += 1;
        }
    }
    assert!(
        failures > 30,
        "most flips must be detected ({failures}/100)"
    );
}

#[test]
fn damaged_archive_members_are_named_errors() {
    let path = require_case_a!();
    let bytes = std::fs::read(&path).expect("read");
    let members = zip_members(&bytes);

    // A flipped byte without rewriting the zip: the CRC check names the member.
    let pkl = pickle_of(&members);
    let at = bytes
        .windows(64)
        .position(|w| w == &pkl[1000..1064])
        .expect("pickle in archive");
    let mut crc_bad = bytes.clone();
    crc_bad[at + 10] ^= 0x20;
    match convert_bytes(&crc_bad) {
        Err(ConvertError::CorruptArchive { member, .. }) => {
            assert_eq!(member.as_deref(), Some("archive/data.pkl"));
        }
        other => panic!("{other:?}"),
    }

    // A storage member removed, and one cut short.
    let without: Vec<_> = members
        .iter()
        .filter(|m| m.0 != "archive/data/5")
        .cloned()
        .collect();
    match convert_bytes(&zip_bytes(&without)) {
        Err(ConvertError::CorruptArchive { member, .. }) => {
            assert_eq!(member.as_deref(), Some("archive/data/5"));
        }
        other => panic!("{other:?}"),
    }
    let mut short = members.clone();
    for m in &mut short {
        if m.0 == "archive/data/7" {
            m.1.truncate(m.1.len() / 2);
        }
    }
    assert!(matches!(
        convert_bytes(&zip_bytes(&short)),
        Err(ConvertError::CorruptArchive { .. })
    ));
    // A zip that is not a torch archive.
    let other = zip_bytes(&[("readme.txt".to_string(), b"hello".to_vec())]);
    assert!(matches!(
        convert_bytes(&other),
        Err(ConvertError::NotACheckpoint { .. })
    ));
}

#[test]
fn cli_fails_cleanly_without_leaving_output() {
    let path = require_case_a!();
    let bin = env!("CARGO_BIN_EXE_cvrecon-convert");
    let dir = tempfile::tempdir().expect("dir");
    let bytes = std::fs::read(&path).expect("read");
    let truncated = dir.path().join("truncated.ckpt");
    std::fs::write(&truncated, &bytes[..bytes.len() / 2]).expect("write");
    let out = dir.path().join("out.cvrm");

    let run = |input: &Path| {
        Command::new(bin)
            .args(["convert"])
            .arg(input)
            .arg("-o")
            .arg(&out)
            .output()
            .expect("run")
    };
    let result = run(&truncated);
    let stderr = String::from_utf8_lossy(&result.stderr);
    assert!(!result.status.success());
    assert_eq!(stderr.lines().count(), 1, "{stderr}");
    assert!(
        stderr.contains("truncated.ckpt") && stderr.contains("corrupt archive"),
        "{stderr}"
    );
    assert!(!stderr.contains("panicked"));
    assert!(!out.exists());
    assert_eq!(std::fs::read_dir(dir.path()).expect("dir").count(), 1);

    let result = run(&path);
    assert!(
        result.status.success(),
        "{}",
        String::from_utf8_lossy(&result.stderr)
    );
    assert!(out.is_file());
    let inspect = Command::new(bin)
        .args(["inspect", "--json"])
        .arg(&out)
        .output()
        .expect("inspect");
    assert!(inspect.status.success());
    let report: serde_json::Value = serde_json::from_slice(&inspect.stdout).expect("json");
    assert_eq!(report["config"]["depth_planes"], 32);
    assert_eq!(report["counts"]["entries"]["folded"], 452);
}
