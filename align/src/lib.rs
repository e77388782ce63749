//! relockit's alignment stage (to come): lidar accumulation along odometry, FPFH + RANSAC global
//! registration, point-to-plane ICP, chained pair alignment, and pixel correspondences. It reads
//! what `gen` wrote through `relockit_core::dataset`, never by calling `gen`.
