//! Pose estimation (section IV): an iterated EKF fuses the LED measurements of
//! both cameras with the arm's kinematic pose, and estimates the hand-eye
//! transform ᴮH_W and the scale K1 online, updating only the states the
//! measurements of each frame can observe (section IV-C). The ECL baseline is
//! the same filter without scale, hand-eye and kinematics; EOL has no filter.

pub mod eol;
pub mod filter;
pub mod model;
pub mod service;
pub mod state;

pub use eol::Eol;
pub use filter::{
    Filter, FilterConfig, FusionError, Gating, Measurements, Start, StereoGeometry, UpdateReport,
    Variant, chi_square_band, initial_covariance, process_noise, start_config,
};
pub use state::{State, Tangent};
