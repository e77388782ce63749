//! relockit's tracking stage (to come): direct image alignment on gray and feature pyramids, an
//! indirect baseline, and the relocalization-tracking benchmark.
