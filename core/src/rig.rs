//! The camera rig: named cameras, each with intrinsics and its mounting `vehicle_from_cam`.

use serde::{Deserialize, Serialize};

use crate::PinholeCamera;
use crate::pose::{Pose, serde_pose};

/// One camera of the rig.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct RigCamera {
    pub name: String,
    pub intrinsics: PinholeCamera,
    #[serde(with = "serde_pose")]
    pub vehicle_from_cam: Pose,
}

/// The cameras mounted on the vehicle.
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
pub struct Rig {
    pub cameras: Vec<RigCamera>,
}

impl Rig {
    /// The camera named `name`.
    pub fn camera(&self, name: &str) -> Option<&RigCamera> {
        self.cameras.iter().find(|c| c.name == name)
    }
}
