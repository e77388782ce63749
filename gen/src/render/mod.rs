//! Rendering with Mitsuba 3: the worker's Python environment, the worker process, and the scene
//! dict it loads.

pub mod pyenv;
pub mod scene;
pub mod worker;
