//! `.npy` (NumPy format 1.0) for float32 matrices, readable by `numpy.load` as they are.

use std::path::Path;

use crate::{Error, Result, atomic};

/// Writes an `(rows.len(), N)` float32 array, atomically.
pub fn write_npy_f32<const N: usize>(path: &Path, rows: &[[f32; N]]) -> Result<()> {
    let mut header = format!(
        "{{'descr': '<f4', 'fortran_order': False, 'shape': ({}, {N}), }}",
        rows.len()
    );
    // Magic (6) + version (2) + length (2) + header + '\n' must be a multiple of 64.
    let pad = (64 - (10 + header.len() + 1) % 64) % 64;
    header.push_str(&" ".repeat(pad));
    header.push('\n');
    let mut bytes = Vec::with_capacity(10 + header.len() + rows.len() * N * 4);
    bytes.extend_from_slice(b"\x93NUMPY\x01\x00");
    bytes.extend_from_slice(&(header.len() as u16).to_le_bytes());
    bytes.extend_from_slice(header.as_bytes());
    for r in rows {
        for v in r {
            bytes.extend_from_slice(&v.to_le_bytes());
        }
    }
    atomic::write_bytes(path, &bytes)
}

/// Reads a float32 `.npy` of shape `(rows, N)` as written by [`write_npy_f32`].
pub fn read_npy_f32<const N: usize>(path: &Path) -> Result<Vec<[f32; N]>> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    let bad = |m: &str| Error::format(path, format!("not a float32 .npy of {N} columns: {m}"));
    if bytes.len() < 10 || &bytes[..6] != b"\x93NUMPY" {
        return Err(bad("no NUMPY magic"));
    }
    let hlen = u16::from_le_bytes([bytes[8], bytes[9]]) as usize;
    let header = std::str::from_utf8(
        bytes
            .get(10..10 + hlen)
            .ok_or_else(|| bad("short header"))?,
    )
    .map_err(|_| bad("header"))?;
    if !header.contains("'<f4'") || header.contains("'fortran_order': True") {
        return Err(bad("dtype or order"));
    }
    let shape = header
        .split("'shape': (")
        .nth(1)
        .and_then(|s| s.split(')').next())
        .ok_or_else(|| bad("shape"))?;
    let dims: Vec<usize> = shape
        .split(',')
        .filter_map(|d| d.trim().parse().ok())
        .collect();
    if dims.len() != 2 || dims[1] != N {
        return Err(bad(&format!("shape ({shape})")));
    }
    let data = &bytes[10 + hlen..];
    if data.len() != dims[0] * N * 4 {
        return Err(bad("truncated"));
    }
    Ok(data
        .chunks_exact(4 * N)
        .map(|c| {
            std::array::from_fn(|i| {
                f32::from_le_bytes([c[4 * i], c[4 * i + 1], c[4 * i + 2], c[4 * i + 3]])
            })
        })
        .collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip_and_header_alignment() {
        let dir = tempfile::tempdir().expect("tempdir");
        let p = dir.path().join("c.npy");
        let rows = vec![[1.0f32, 2.0, 3.0, 4.5], [-1.0, 0.0, 0.25, 1e6]];
        write_npy_f32(&p, &rows).expect("write");
        let bytes = std::fs::read(&p).expect("read");
        let hlen = u16::from_le_bytes([bytes[8], bytes[9]]) as usize;
        assert_eq!((10 + hlen) % 64, 0);
        assert_eq!(read_npy_f32::<4>(&p).expect("read"), rows);
        assert!(read_npy_f32::<3>(&p).is_err());
    }
}
