//! Writes go through a temporary file and a rename: success leaves only the
//! target, failure leaves whatever was there before.

mod common;

use std::fs;
use std::os::unix::fs::PermissionsExt;
use std::path::Path;

use common::{episode, generator, sample_dataset, sample_key, scratch_dir};
use pd_data::{DataError, Dataset, dataset_path};
use pd_sim::Suite;

fn names_in(dir: &Path) -> Vec<String> {
    let mut names: Vec<String> = fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    names.sort();
    names
}

#[test]
fn success_leaves_only_the_target() {
    let dir = scratch_dir("atomic-success");
    let path = dataset_path(&dir, sample_key());
    sample_dataset().write(&path).unwrap();
    assert_eq!(
        names_in(path.parent().unwrap()),
        vec!["task003-expert.safetensors"]
    );
    sample_dataset().write(&path).unwrap();
    assert_eq!(
        names_in(path.parent().unwrap()),
        vec!["task003-expert.safetensors"]
    );
}

#[test]
fn a_directory_in_the_way_is_left_alone() {
    let dir = scratch_dir("atomic-directory");
    let path = dir.join("in-the-way.safetensors");
    fs::create_dir(&path).unwrap();
    fs::write(path.join("keep.txt"), "kept").unwrap();

    let error = sample_dataset().write(&path).unwrap_err();
    assert!(matches!(error, DataError::Write { .. }), "{error:?}");
    assert!(
        error.to_string().contains("in-the-way.safetensors"),
        "{error}"
    );
    assert_eq!(fs::read_to_string(path.join("keep.txt")).unwrap(), "kept");
    assert_eq!(
        names_in(&dir),
        vec!["in-the-way.safetensors"],
        "a temporary file was left behind"
    );
}

#[test]
fn a_read_only_folder_keeps_the_old_file() {
    let dir = scratch_dir("atomic-read-only");
    let path = dir.join("data.safetensors");
    let old = Dataset::from_episodes(
        sample_key(),
        generator(),
        1,
        &[episode(Suite::CheetahVel, 3, 0.0, false, false)],
    )
    .unwrap();
    old.write(&path).unwrap();
    let old_bytes = fs::read(&path).unwrap();

    fs::set_permissions(&dir, fs::Permissions::from_mode(0o555)).unwrap();
    // Root ignores folder permissions: there is then nothing to test here
    // (the directory test above covers a failing rename).
    let enforced = fs::write(dir.join("probe"), "").is_err();
    let result = enforced.then(|| sample_dataset().write(&path));
    fs::set_permissions(&dir, fs::Permissions::from_mode(0o755)).unwrap();
    let Some(result) = result else {
        eprintln!("skipped: folder permissions are not enforced for this user (root)");
        return;
    };

    let error = result.unwrap_err();
    assert!(matches!(error, DataError::Write { .. }), "{error:?}");
    assert!(error.to_string().contains("unchanged"), "{error}");
    assert_eq!(fs::read(&path).unwrap(), old_bytes);
    assert_eq!(names_in(&dir), vec!["data.safetensors"]);
    assert_eq!(Dataset::load(&path, Some(sample_key())).unwrap(), old);
}

#[test]
fn a_parent_that_is_a_file_fails_cleanly() {
    let dir = scratch_dir("atomic-parent-file");
    fs::write(dir.join("cheetah-vel"), "not a folder").unwrap();
    let error = sample_dataset()
        .write(&dataset_path(&dir, sample_key()))
        .unwrap_err();
    assert!(matches!(error, DataError::Write { .. }), "{error:?}");
    assert_eq!(
        fs::read_to_string(dir.join("cheetah-vel")).unwrap(),
        "not a folder"
    );
    assert_eq!(names_in(&dir), vec!["cheetah-vel"]);
}
