//! Where the MuJoCo model files are and how they are loaded. scripts/setup.sh
//! extracts them from the pinned wheels into `.cache/assets`; `PD_ASSETS_DIR`
//! points elsewhere.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use mujoco_rs::prelude::{MjModel, MjtObjBase};

use crate::SimError;
use crate::robot::Robot;

/// The folder the model files are read from.
pub fn assets_dir() -> PathBuf {
    match std::env::var_os("PD_ASSETS_DIR") {
        Some(dir) => PathBuf::from(dir),
        None => Path::new(env!("CARGO_MANIFEST_DIR")).join("../../.cache/assets"),
    }
}

fn model_path(robot: Robot) -> PathBuf {
    let relative = match robot {
        Robot::Cheetah => "gymnasium/half_cheetah.xml",
        Robot::Ant => "gymnasium/ant.xml",
        Robot::Sawyer => "metaworld/sawyer_xyz/sawyer_reach_v3.xml",
    };
    assets_dir().join(relative)
}

/// A compiled model with the ids the environments look up on every step.
#[derive(Debug)]
pub struct RobotModel {
    pub robot: Robot,
    pub path: PathBuf,
    pub mj: Arc<MjModel>,
    /// Names of the bodies, world body excluded, in id order (id = index + 1).
    pub body_names: Vec<String>,
    /// The torso (cheetah, ant) or the hand (Sawyer).
    pub main_body: usize,
    pub sawyer: Option<SawyerIds>,
}

/// Ids in the Sawyer scene used for the reach observation and reward.
#[derive(Debug, Clone, Copy)]
pub struct SawyerIds {
    pub mocap: usize,
    pub right_claw: usize,
    pub left_claw: usize,
    pub object: usize,
    pub right_tip: usize,
    pub left_tip: usize,
    /// qpos address of the object's free joint.
    pub object_qpos: usize,
    pub object_qvel: usize,
}

/// The pinned half_cheetah.xml uses `settotalmass`, which MuJoCo 3.17 warns
/// is deprecated on every load; the model is what the benchmark defines, so
/// that one warning is dropped and every other one still reaches stderr.
const KNOWN_MODEL_WARNING: &str = "compiler attribute 'settotalmass' is deprecated";

unsafe extern "C" fn warn_unless_known(message: *const std::ffi::c_char) {
    // SAFETY: MuJoCo passes a NUL-terminated message that lives for the call.
    let message = unsafe { std::ffi::CStr::from_ptr(message) }.to_string_lossy();
    if !message.contains(KNOWN_MODEL_WARNING) {
        eprintln!("MuJoCo warning: {message}");
    }
}

fn install_warning_filter() {
    static INSTALL: std::sync::Once = std::sync::Once::new();
    // SAFETY: written once, before any model is loaded by this crate, under a Once.
    INSTALL
        .call_once(|| unsafe { mujoco_rs::mujoco_c::mju_user_warning = Some(warn_unless_known) });
}

impl RobotModel {
    pub fn load(robot: Robot) -> Result<Arc<RobotModel>, SimError> {
        install_warning_filter();
        let path = model_path(robot);
        if !path.is_file() {
            return Err(SimError::MissingModel { path });
        }
        let mut mj = MjModel::from_xml(&path).map_err(|e| SimError::ModelLoad {
            path: path.clone(),
            message: format!("{e:?}"),
        })?;
        let lookup = |mj: &MjModel, kind: MjtObjBase, name: &str| {
            mj.name_to_id(kind, name)
                .ok_or_else(|| SimError::ModelLoad {
                    path: path.clone(),
                    message: format!("the model has no {kind:?} named '{name}'"),
                })
        };
        let main_body = lookup(
            &mj,
            MjtObjBase::mjOBJ_BODY,
            if robot == Robot::Sawyer {
                "hand"
            } else {
                "torso"
            },
        )?;
        let sawyer = if robot == Robot::Sawyer {
            let mocap_body = lookup(&mj, MjtObjBase::mjOBJ_BODY, "mocap")?;
            let object_joint = lookup(&mj, MjtObjBase::mjOBJ_JOINT, "objjoint")?;
            let ids = SawyerIds {
                mocap: mj.body_mocapid()[mocap_body] as usize,
                right_claw: lookup(&mj, MjtObjBase::mjOBJ_BODY, "rightclaw")?,
                left_claw: lookup(&mj, MjtObjBase::mjOBJ_BODY, "leftclaw")?,
                object: lookup(&mj, MjtObjBase::mjOBJ_BODY, "obj")?,
                right_tip: lookup(&mj, MjtObjBase::mjOBJ_SITE, "rightEndEffector")?,
                left_tip: lookup(&mj, MjtObjBase::mjOBJ_SITE, "leftEndEffector")?,
                object_qpos: mj.jnt_qposadr()[object_joint] as usize,
                object_qvel: mj.jnt_dofadr()[object_joint] as usize,
            };
            // Meta-World resets the mocap weld to an identity offset with torque
            // scale 5 (relpose quaternion (-1, 0, 0, 0)), so the hand follows the
            // mocap target rigidly.
            // SAFETY: eq_data has neq rows of mjNEQDATA entries; only weld rows are written.
            let eq_types: Vec<_> = mj.eq_type().to_vec();
            let eq_data = unsafe { mj.eq_data_mut() };
            for (row, kind) in eq_data.iter_mut().zip(eq_types) {
                if kind == mujoco_rs::prelude::MjtEq::mjEQ_WELD {
                    row.fill(0.0);
                    row[6] = -1.0;
                    row[10] = 5.0;
                }
            }
            Some(ids)
        } else {
            None
        };
        let nbody = mj.ffi().nbody as usize;
        let body_names = (1..nbody)
            .map(|id| {
                mj.id_to_name(MjtObjBase::mjOBJ_BODY, id)
                    .unwrap_or("")
                    .to_string()
            })
            .collect();
        Ok(Arc::new(RobotModel {
            robot,
            path,
            mj: Arc::new(mj),
            body_names,
            main_body,
            sawyer,
        }))
    }
}
