//! Without its trained policy file the ant's expert says which file is
//! missing and the command that makes it; random data needs no expert. Its
//! own test binary: it points PD_EXPERTS_DIR at an empty folder.

use pd_experts::{BehaviourPolicy, ExpertError, Quality};
use pd_sim::{Env, Suite};

#[test]
fn a_missing_ant_expert_names_the_file_and_the_command() {
    let empty = std::env::temp_dir().join(format!("pd-no-experts-{}", std::process::id()));
    std::fs::create_dir_all(&empty).unwrap();
    // SAFETY: the only test of this binary; nothing else reads the environment meanwhile.
    unsafe { std::env::set_var("PD_EXPERTS_DIR", &empty) };
    let env = Env::new(Suite::AntDir, 6).unwrap();
    for quality in [Quality::Expert, Quality::Medium] {
        let err = BehaviourPolicy::new(&env, quality, 0)
            .err()
            .expect("no ant expert in an empty folder");
        assert!(
            matches!(&err, ExpertError::MissingExpert { suite: "ant-dir", path } if path == &empty.join("ant.safetensors")),
            "{err:?}"
        );
        assert!(
            err.to_string().contains("pd expert train --suite ant-dir"),
            "{err}"
        );
    }
    assert!(
        BehaviourPolicy::new(&env, Quality::Random, 0).is_ok(),
        "random data needs no expert"
    );
    std::fs::remove_dir_all(&empty).unwrap();
}
