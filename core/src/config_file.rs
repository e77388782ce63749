//! One loader for every TOML settings file (scene, weather, training, tracker, lidar odometry):
//! the file's values override the defaults in code, an unknown key or a bad value is an error
//! naming the file, the key and the line, and the result is validated before use.

use std::path::Path;

use serde::de::DeserializeOwned;

use crate::{Error, Result};

/// A settings type that can say what is wrong with its values (ranges, consistency).
pub trait Validate {
    /// `Err(message)` naming the key and the allowed range.
    fn validate(&self) -> std::result::Result<(), String> {
        Ok(())
    }
}

/// Parses TOML `text` (from `origin`, named in errors) and validates it.
pub fn parse_toml<T: DeserializeOwned + Validate>(text: &str, origin: &Path) -> Result<T> {
    let v: T = toml::from_str(text).map_err(|e| Error::format(origin, e.to_string()))?;
    v.validate().map_err(|m| Error::format(origin, m))?;
    Ok(v)
}

/// Reads, parses and validates the TOML file `path`.
pub fn load_toml<T: DeserializeOwned + Validate>(path: &Path) -> Result<T> {
    let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
    parse_toml(&text, path)
}

/// `Err` unless `v` is finite and within `lo..=hi`, naming `key`.
pub fn check_range(key: &str, v: f64, lo: f64, hi: f64) -> std::result::Result<(), String> {
    if v.is_finite() && (lo..=hi).contains(&v) {
        Ok(())
    } else {
        Err(format!("{key} = {v}: must be within {lo} ..= {hi}"))
    }
}

/// The values a config fuzz test gives every numeric key ([`numeric_keys`]): not a number,
/// infinity, negative, zero, huge.
pub const HOSTILE_NUMBERS: [f64; 5] = [f64::NAN, f64::INFINITY, -1.0, 0.0, 1e12];

/// One step of a key's path in a TOML document: a table key or an array index.
#[derive(Clone, Debug, PartialEq)]
pub enum KeyStep {
    Key(String),
    Index(usize),
}

/// The dotted name of a key path (`town.blocks[0]`).
pub fn key_name(path: &[KeyStep]) -> String {
    let mut s = String::new();
    for step in path {
        match step {
            KeyStep::Key(k) if s.is_empty() => s.push_str(k),
            KeyStep::Key(k) => {
                s.push('.');
                s.push_str(k);
            }
            KeyStep::Index(i) => s.push_str(&format!("[{i}]")),
        }
    }
    s
}

/// Every numeric value (integer or float) of `doc` with its path: what a config fuzz test varies,
/// taken from a config struct serialised with every default, so a new key is covered the day it
/// is added.
pub fn numeric_keys(doc: &toml::Value) -> Vec<Vec<KeyStep>> {
    fn walk(v: &toml::Value, path: &mut Vec<KeyStep>, out: &mut Vec<Vec<KeyStep>>) {
        match v {
            toml::Value::Integer(_) | toml::Value::Float(_) => out.push(path.clone()),
            toml::Value::Table(t) => {
                for (k, v) in t {
                    path.push(KeyStep::Key(k.clone()));
                    walk(v, path, out);
                    path.pop();
                }
            }
            toml::Value::Array(a) => {
                for (i, v) in a.iter().enumerate() {
                    path.push(KeyStep::Index(i));
                    walk(v, path, out);
                    path.pop();
                }
            }
            _ => {}
        }
    }
    let mut out = Vec::new();
    walk(doc, &mut Vec::new(), &mut out);
    out
}

/// `doc` with the value at `path` replaced by `v` (an integer where the key holds one and `v` is
/// a whole number that fits, else a float: a float in an integer key must be refused by name).
pub fn with_number(doc: &toml::Value, path: &[KeyStep], v: f64) -> toml::Value {
    let mut out = doc.clone();
    let mut at = &mut out;
    for step in path {
        at = match (step, at) {
            (KeyStep::Key(k), toml::Value::Table(t)) => t.get_mut(k).expect("key of the path"),
            (KeyStep::Index(i), toml::Value::Array(a)) => &mut a[*i],
            _ => unreachable!("a path from numeric_keys"),
        };
    }
    let integer = matches!(at, toml::Value::Integer(_));
    *at = if integer && v.fract() == 0.0 && v.abs() < 9e15 {
        toml::Value::Integer(v as i64)
    } else {
        toml::Value::Float(v)
    };
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[derive(serde::Deserialize, Debug)]
    #[serde(deny_unknown_fields)]
    struct Demo {
        size: f64,
    }

    impl Validate for Demo {
        fn validate(&self) -> std::result::Result<(), String> {
            check_range("size", self.size, 0.0, 10.0)
        }
    }

    #[test]
    fn numeric_keys_are_found_and_replaced() {
        let doc: toml::Value =
            toml::from_str("a = 1\nb = \"x\"\n[t]\nc = [2.5, 3]\nd = true\n").expect("toml");
        let keys = numeric_keys(&doc);
        let names: Vec<String> = keys.iter().map(|k| key_name(k)).collect();
        assert_eq!(names, vec!["a", "t.c[0]", "t.c[1]"]);
        let v = with_number(&doc, &keys[2], f64::NAN);
        assert!(v["t"]["c"][1].as_float().is_some_and(f64::is_nan));
        let v = with_number(&doc, &keys[0], -1.0);
        assert_eq!(v["a"].as_integer(), Some(-1));
        let v = with_number(&doc, &keys[0], 1e12);
        assert_eq!(v["a"].as_integer(), Some(1_000_000_000_000));
    }

    #[test]
    fn errors_name_the_file_key_and_range() {
        let p = Path::new("demo.toml");
        assert_eq!(parse_toml::<Demo>("size = 2.0", p).expect("ok").size, 2.0);
        let e = parse_toml::<Demo>("sise = 2.0", p)
            .expect_err("typo")
            .to_string();
        assert!(
            e.contains("demo.toml") && e.contains("sise") && e.contains("line 1"),
            "{e}"
        );
        let e = parse_toml::<Demo>("size = 20.0", p)
            .expect_err("range")
            .to_string();
        assert!(
            e.contains("demo.toml") && e.contains("size = 20") && e.contains("10"),
            "{e}"
        );
        let e = load_toml::<Demo>(Path::new("/nonexistent/demo.toml")).expect_err("missing");
        assert!(e.to_string().contains("/nonexistent/demo.toml"), "{e}");
    }
}
