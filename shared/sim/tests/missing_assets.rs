//! Guards the error for missing model files: with `PD_ASSETS_DIR` pointing at
//! an empty folder every robot fails with `MissingModel`, naming the file and
//! telling the user to run scripts/setup.sh. Its own test binary with a
//! single test, because the variable is process-wide.

use pd_sim::{BatchEnv, Env, SimError, Suite, assets_dir};

#[test]
fn missing_model_files_point_to_the_setup_script() {
    let empty = std::env::temp_dir().join(format!("pd-sim-no-assets-{}", std::process::id()));
    std::fs::create_dir_all(&empty).unwrap();
    // SAFETY: the only test of this binary; nothing else reads the environment concurrently.
    unsafe { std::env::set_var("PD_ASSETS_DIR", &empty) };
    assert_eq!(assets_dir(), empty);

    for (suite, file) in [
        (Suite::CheetahVel, "gymnasium/half_cheetah.xml"),
        (Suite::AntDir, "gymnasium/ant.xml"),
        (Suite::Reach, "metaworld/sawyer_xyz/sawyer_reach_v3.xml"),
    ] {
        let err = Env::new(suite, 0).unwrap_err();
        match &err {
            SimError::MissingModel { path } => assert_eq!(path, &empty.join(file), "{suite}"),
            other => panic!("{suite}: expected MissingModel, got {other:?}"),
        }
        let text = err.to_string();
        assert!(text.contains("scripts/setup.sh"), "{text}");
        assert!(
            text.contains(&empty.join(file).display().to_string()),
            "{text}"
        );

        let err = BatchEnv::new(suite, &[0, 1]).unwrap_err();
        assert!(
            matches!(err, SimError::MissingModel { .. }),
            "{suite} batch: {err:?}"
        );
    }
    // Input errors are still reported before the model is looked for.
    assert!(matches!(
        Env::new(Suite::CheetahVel, 40),
        Err(SimError::UnknownTask { .. })
    ));
    assert!(matches!(
        BatchEnv::new(Suite::CheetahVel, &[]),
        Err(SimError::EmptyBatch)
    ));
    std::fs::remove_dir(&empty).unwrap();
}
