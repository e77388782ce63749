//! The end-to-end tests, one binary: every module runs the real CLI (real Mitsuba, real ICP, real
//! training, real tracking) on tiny generated data. One test binary links the workspace, rerun and
//! burn once instead of once per file.

mod common;

mod align;
mod camera_model;
mod docs;
mod errors;
mod evaluate;
mod generate_benchmark;
mod house;
mod lidar_odometry;
mod reliability;
mod reproduce;
mod robotcar;
mod sensors;
mod slurm;
mod track;
mod train;
