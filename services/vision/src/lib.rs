//! Gripper measurement (section V, Fig. 5): LED candidates by colour filtering
//! and blobs, their association with predicted LEDs by global matching, and
//! the autonomous initialisation of pose, scale and hand-eye transform.

pub mod associate;
pub mod detect;
pub mod init;
pub mod model;
pub mod object;
pub mod service;

pub use associate::{Association, Matcher};
pub use detect::{Candidate, ColourFilter, Detector, Roi};
pub use init::{InitError, Initialisation, PoseFit, StereoSource, fit_pose_and_scale, initialise};
pub use model::{CameraView, project_led, project_led_jacobian, triangulate};
pub use object::{GripperBelief, ObjectTracker, ObjectView};
