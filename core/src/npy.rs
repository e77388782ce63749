//! `.npy` (NumPy format 1.0) for float32 matrices, readable by `numpy.load` as they are.

use std::path::Path;

use crate::{Error, Result, atomic};

/// Writes an `(rows.len(), N)` float32 array, atomically.
pub fn write_npy_f32<const N: usize>(path: &Path, rows: &[[f32; N]]) -> Result<()> {
    let flat: Vec<f32> = rows.iter().flatten().copied().collect();
    write_npy_f32_array(path, &[rows.len(), N], &flat)
}

/// Writes a C-order float32 array of any `shape`, atomically.
pub fn write_npy_f32_array(path: &Path, shape: &[usize], data: &[f32]) -> Result<()> {
    let expected: usize = shape.iter().product();
    if expected != data.len() {
        return Err(Error::format(
            path,
            format!("{} values do not fill shape {shape:?}", data.len()),
        ));
    }
    let dims: Vec<String> = shape.iter().map(usize::to_string).collect();
    let shape_text = if dims.len() == 1 {
        format!("{},", dims[0])
    } else {
        dims.join(", ")
    };
    let mut header =
        format!("{{'descr': '<f4', 'fortran_order': False, 'shape': ({shape_text}), }}");
    // Magic (6) + version (2) + length (2) + header + '\n' must be a multiple of 64.
    let pad = (64 - (10 + header.len() + 1) % 64) % 64;
    header.push_str(&" ".repeat(pad));
    header.push('\n');
    let mut bytes = Vec::with_capacity(10 + header.len() + data.len() * 4);
    bytes.extend_from_slice(b"\x93NUMPY\x01\x00");
    bytes.extend_from_slice(&(header.len() as u16).to_le_bytes());
    bytes.extend_from_slice(header.as_bytes());
    for v in data {
        bytes.extend_from_slice(&v.to_le_bytes());
    }
    atomic::write_bytes(path, &bytes)
}

/// Reads a float32 `.npy` of shape `(rows, N)` as written by [`write_npy_f32`].
pub fn read_npy_f32<const N: usize>(path: &Path) -> Result<Vec<[f32; N]>> {
    let (shape, data) = read_npy_f32_array(path)?;
    if shape.len() != 2 || shape[1] != N {
        return Err(Error::format(
            path,
            format!("not a float32 .npy of {N} columns: shape {shape:?}"),
        ));
    }
    Ok(data
        .chunks_exact(N)
        .map(|c| std::array::from_fn(|i| c[i]))
        .collect())
}

/// Reads a C-order float32 `.npy` of any shape: `(shape, values)`.
pub fn read_npy_f32_array(path: &Path) -> Result<(Vec<usize>, Vec<f32>)> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    let bad = |m: &str| Error::format(path, format!("not a float32 .npy: {m}"));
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
        .map(str::trim)
        .filter(|d| !d.is_empty())
        .map(|d| d.parse().map_err(|_| bad(&format!("shape ({shape})"))))
        .collect::<Result<_>>()?;
    // Checked arithmetic: a crafted shape must not wrap around to a small size.
    let bytes_needed = dims
        .iter()
        .try_fold(4usize, |acc, d| acc.checked_mul(*d))
        .ok_or_else(|| bad(&format!("shape ({shape}) is too large")))?;
    let data = &bytes[10 + hlen..];
    if data.len() != bytes_needed {
        return Err(bad(&format!(
            "{}: {} data bytes for shape ({shape}), which needs {bytes_needed}",
            if data.len() < bytes_needed {
                "truncated"
            } else {
                "too long"
            },
            data.len(),
        )));
    }
    let values = data
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
        .collect();
    Ok((dims, values))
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
        let q = dir.path().join("f.npy");
        let cube: Vec<f32> = (0..24).map(|i| i as f32).collect();
        write_npy_f32_array(&q, &[2, 3, 4], &cube).expect("write");
        assert_eq!(read_npy_f32_array(&q).expect("read"), (vec![2, 3, 4], cube));
        assert!(write_npy_f32_array(&q, &[5], &[1.0]).is_err());
        // A truncated file is named as such.
        let bytes = std::fs::read(&p).expect("read");
        std::fs::write(&p, &bytes[..bytes.len() - 3]).expect("write");
        let e = read_npy_f32::<4>(&p)
            .expect_err("must be refused")
            .to_string();
        assert!(e.contains("truncated") && e.contains("c.npy"), "{e}");
        // A shape whose size overflows is named, not wrapped around.
        let header =
            "{'descr': '<f4', 'fortran_order': False, 'shape': (4611686018427387904, 4), }";
        let mut crafted = b"\x93NUMPY\x01\x00".to_vec();
        crafted.extend((header.len() as u16).to_le_bytes());
        crafted.extend(header.as_bytes());
        std::fs::write(&p, &crafted).expect("write");
        let e = read_npy_f32_array(&p).expect_err("refused").to_string();
        assert!(e.contains("too large"), "{e}");
    }
}
