//! relockit's alignment stage: how ground truth between real sequences is made (lidar accumulated
//! along odometry, FPFH + RANSAC global registration, point-to-plane ICP, chained along the route),
//! and the pixel correspondences training needs. Reads what `gen` wrote through
//! `relockit_core::dataset`, never by calling `gen`.

pub mod correspondences;
pub mod fpfh;
pub mod grid;
pub mod icp;
pub mod normals;
pub mod ransac;
pub mod synthetic;
