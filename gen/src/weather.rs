//! Weathers: appearance only. Geometry never changes with the weather, so the same 3D points can be
//! matched across weathers. A weather sets the light (sun, sky, street lights), the wetness of the
//! ground (glossy, darker), snow cover on upward surfaces, fog and falling rain or snow.

use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::{GenError, Result};

/// One weather preset (`scenes/weather/<name>.toml`).
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct Weather {
    pub description: String,
    /// Sun elevation above the horizon and azimuth (counter-clockwise from +x), degrees.
    pub sun_elevation_deg: f64,
    pub sun_azimuth_deg: f64,
    /// Sun irradiance, linear RGB (0 = no direct sun).
    pub sun_irradiance: [f64; 3],
    /// Sky radiance, linear RGB (a constant environment).
    pub sky_radiance: [f64; 3],
    /// 0 = dry, 1 = puddles: glossy dark road and sidewalks.
    pub wetness: f64,
    /// 0..1: snow cover on the ground and roofs.
    pub snow_cover: f64,
    /// Fog extinction per metre (0 = none) and its colour (linear RGB).
    pub fog_density: f64,
    pub fog_color: [f64; 3],
    /// Falling rain streaks, 0..1.
    pub rain: f64,
    /// Falling snow flakes, 0..1.
    pub snowfall: f64,
    /// Street-light intensity (point lights, linear RGB W/sr; 0 = off).
    pub street_lights: [f64; 3],
    /// Exposure multiplier applied before sRGB encoding.
    pub exposure: f64,
}

impl Default for Weather {
    fn default() -> Self {
        Weather {
            description: String::new(),
            sun_elevation_deg: 55.0,
            sun_azimuth_deg: 30.0,
            sun_irradiance: [3.0, 2.9, 2.7],
            sky_radiance: [0.45, 0.55, 0.75],
            wetness: 0.0,
            snow_cover: 0.0,
            fog_density: 0.0,
            fog_color: [0.7, 0.72, 0.75],
            rain: 0.0,
            snowfall: 0.0,
            street_lights: [0.0; 3],
            exposure: 1.0,
        }
    }
}

impl relockit_core::config_file::Validate for Weather {
    fn validate(&self) -> std::result::Result<(), String> {
        Weather::validate(self)
    }
}

impl Weather {
    /// Range checks; the message names the field.
    pub fn validate(&self) -> std::result::Result<(), String> {
        let unit = [
            ("wetness", self.wetness),
            ("snow_cover", self.snow_cover),
            ("rain", self.rain),
            ("snowfall", self.snowfall),
        ];
        for (name, v) in unit {
            if !(0.0..=1.0).contains(&v) {
                return Err(format!("{name} = {v} must be within 0..=1"));
            }
        }
        let colours = [
            ("sun_irradiance", self.sun_irradiance),
            ("sky_radiance", self.sky_radiance),
            ("fog_color", self.fog_color),
            ("street_lights", self.street_lights),
        ];
        for (name, c) in colours {
            if c.iter().any(|v| !(v.is_finite() && *v >= 0.0)) {
                return Err(format!("{name} = {c:?} must be non-negative numbers"));
            }
        }
        if !(self.fog_density.is_finite() && self.fog_density >= 0.0) {
            return Err(format!("fog_density = {} must be >= 0", self.fog_density));
        }
        if !(self.exposure.is_finite() && self.exposure > 0.0) {
            return Err(format!("exposure = {} must be positive", self.exposure));
        }
        for (name, v) in [
            ("sun_elevation_deg", self.sun_elevation_deg),
            ("sun_azimuth_deg", self.sun_azimuth_deg),
        ] {
            relockit_core::config_file::check_range(name, v, -360.0, 360.0)?;
        }
        for (name, v) in [
            ("fog_density", self.fog_density),
            ("exposure", self.exposure),
        ] {
            relockit_core::config_file::check_range(name, v, 0.0, 1e6)?;
        }
        for (name, c) in [
            ("sun_irradiance", self.sun_irradiance),
            ("sky_radiance", self.sky_radiance),
            ("fog_color", self.fog_color),
            ("street_lights", self.street_lights),
        ] {
            for x in c {
                relockit_core::config_file::check_range(name, x, 0.0, 1e9)?;
            }
        }
        Ok(())
    }

    /// Direction the sunlight travels (world frame, pointing down from the sun).
    pub fn sun_direction(&self) -> [f64; 3] {
        let (el, az) = (
            self.sun_elevation_deg.to_radians(),
            self.sun_azimuth_deg.to_radians(),
        );
        [-el.cos() * az.cos(), -el.cos() * az.sin(), -el.sin()]
    }

    pub fn has_sun(&self) -> bool {
        self.sun_irradiance.iter().any(|v| *v > 0.0) && self.sun_elevation_deg > 0.0
    }

    pub fn has_street_lights(&self) -> bool {
        self.street_lights.iter().any(|v| *v > 0.0)
    }
}

/// Loads `<dir>/weather/<name>.toml`; the error lists the weathers that exist.
pub fn load_weather(dir: &Path, name: &str) -> Result<Weather> {
    let wdir = dir.join("weather");
    let path = wdir.join(format!("{name}.toml"));
    if !path.is_file() {
        let mut known: Vec<String> = std::fs::read_dir(&wdir)
            .map(|rd| {
                rd.flatten()
                    .filter_map(|e| {
                        e.file_name()
                            .to_str()?
                            .strip_suffix(".toml")
                            .map(str::to_string)
                    })
                    .collect()
            })
            .unwrap_or_default();
        known.sort();
        return Err(GenError::Other(format!(
            "unknown weather {name:?}: {} does not exist (known: {})",
            path.display(),
            if known.is_empty() {
                "none".to_string()
            } else {
                known.join(", ")
            }
        )));
    }
    Ok(relockit_core::config_file::load_toml(&path)?)
}
